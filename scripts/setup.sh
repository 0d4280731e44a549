#!/usr/bin/env bash
# Creates .venv and installs omnipq with its test tools; safe to rerun.
# open3d's import links to system libraries: libusb-1.0 everywhere, and on Linux the GL,
# EGL and X11 client libraries (measured with ldd on open3d 0.20's pybind module).
set -euo pipefail
cd "$(dirname "$0")/.."
SELF=scripts/setup.sh
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "setup: omnipq needs Python 3.11 or newer (tomllib); set PYTHON=python3.11 or newer" >&2
  exit 1
fi

# ctypes finds a library without ldconfig on PATH (a non-root Debian user) and on macOS.
has_library() {
  "$PYTHON" -c "import ctypes.util, sys; sys.exit(ctypes.util.find_library('$1') is None)"
}
missing=()
has_library usb-1.0 || missing+=(libusb-1.0-0)
if [ "$(uname -s)" = Linux ]; then
  has_library GL || missing+=(libgl1)
  has_library EGL || missing+=(libegl1)
  has_library X11 || missing+=(libx11-6)
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${missing[*]} (needed by open3d)"
    apt-get update -qq >/dev/null && apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: open3d needs system libraries that are missing; install them first:" >&2
    echo "       sudo apt-get install -y ${missing[*]}   (Debian/Ubuntu)" >&2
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
