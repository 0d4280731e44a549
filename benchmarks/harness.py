"""What every benchmark script shares: the provenance its result carries, best-of timing,
and writing the result where ``collect_results.py`` gathers it into RESULTS.md.

A number in RESULTS.md is only as good as the line that says how to make it again, so
every result file opens with the same three lines, built here once:

    command: `.venv/bin/python benchmarks/bench_x.py --quick`
    date: 2026-12-25T03:10:00
    machine: Linux-...-x86_64, x86_64, 2 CPUs, load 1.1, python 3.12.3, numpy ..., torch ...

Scripts run as ``.venv/bin/python benchmarks/<name>.py`` from the repository root, which
puts this folder on ``sys.path``; tests that import a script prepend it themselves.
"""

from __future__ import annotations

import datetime
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

from omnipq.atomic import write_text_atomically

REPOSITORY = Path(__file__).resolve().parents[1]
# The libraries whose version a result names, when the script has imported them.
LIBRARIES = ("numpy", "torch", "ray", "open3d", "scipy")


def command() -> str:
    """The command line that ran this script, as it is retyped from the repository root."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(REPOSITORY)
    except ValueError:
        pass  # a script outside the repository: the path as given still names it
    return " ".join([".venv/bin/python", str(script), *sys.argv[1:]])


def machine(*details: str) -> str:
    """The platform, processor, CPU count, load, and the versions of python and of the
    libraries the script has imported, then the script's own details (thread counts).

    The one-minute load average is part of it because this machine is shared: a ratio is
    measured side by side in one run, but an absolute time is only as quiet as the load.
    """
    versions = [
        f"{name} {sys.modules[name].__version__}" for name in LIBRARIES if name in sys.modules
    ]
    parts = [
        platform.platform(),
        processor(),
        f"{os.cpu_count()} CPUs",
        load(),
        f"python {sys.version.split()[0]}",
        *versions,
        *details,
    ]
    return ", ".join(parts)


def load() -> str:
    """The one-minute load average, where the platform keeps one."""
    try:
        return f"load {os.getloadavg()[0]:.1f}"
    except OSError:
        return "load unknown"


def processor() -> str:
    """The CPU's model name (``/proc/cpuinfo``), which ``platform`` leaves out on Linux: the
    same code runs at other speeds on the AMD and Intel machines this project trains on."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(*details: str) -> list[str]:
    """The command, date and machine lines a result file opens with (markdown hard breaks)."""
    return [
        f"command: `{command()}`  ",
        f"date: {datetime.datetime.now().isoformat(timespec='seconds')}  ",
        f"machine: {machine(*details)}  ",
    ]


def best_time(fn: Callable[[], object], repeats: int, warmup: bool = True) -> float:
    """Best wall time in seconds of ``repeats`` calls of ``fn`` (after one warm-up call).

    The minimum, not the mean: on a shared machine other work only ever adds time, so the
    fastest call is the closest to what the code itself costs.
    """
    if warmup:
        fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def publish(text: str, out: Path) -> None:
    """Print ``text`` and write it to ``out`` atomically (a crash leaves the old result whole)."""
    text = text if text.endswith("\n") else text + "\n"
    print(text, end="")
    write_text_atomically(out, text)
    print(f"wrote {out}")
