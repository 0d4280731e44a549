#!/usr/bin/env bash
# Creates .venv and installs omnipq with its test tools; safe to rerun.
# The one system library needed is libusb-1.0 (open3d's import links to it).
set -euo pipefail
cd "$(dirname "$0")/.."
SELF=scripts/setup.sh
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: open3d needs the system library libusb-1.0; install it first:" >&2
    echo "       sudo apt-get install -y libusb-1.0-0   (Debian/Ubuntu)" >&2
    echo "       brew install libusb                    (macOS)" >&2
    exit 1
  fi
fi

stamp="$VENV/.omnipq-installed"
if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt "$SELF" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
# torch first, pinned: the CPU wheel; a bare 'torch' requirement would pull a multi-GB CUDA build.
"$VENV/bin/pip" install -q torch==2.13.0
# Named again beside the package: pip 26's resolver otherwise replaces the installed CPU
# wheel by a newer CUDA build that the range also admits (seen: torch 2.14.1+cu130, 5 GB).
"$VENV/bin/pip" install -q -e ".[dev]" torch==2.13.0
touch "$stamp"
echo "setup: $VENV ready"
