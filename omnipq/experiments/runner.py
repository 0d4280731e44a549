"""Running a grid: one cell's training and its record, the students' scores, the lock that
keeps two sittings off one cell, and the ``omnipq experiment`` command.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path

from omnipq.atomic import write_text_atomically
from omnipq.config import config_to_dict, load_config
from omnipq.experiments.grid import (
    PRETRAIN_WEIGHTS,
    STUDENT_EVAL,
    Cell,
    GridSpec,
    cell_overrides,
    ensure_datasets,
    load_grid,
    method_reads,
    selected_cells,
    stale_keys,
)
from omnipq.experiments.summary import final_f1, markdown_tables, write_summary

log = logging.getLogger(__name__)


def run_cell(cell: Cell, spec: GridSpec, folders: dict[str, str], out: Path) -> dict:
    from omnipq.training.checkpoint import export_weights
    from omnipq.training.local import CHECKPOINT_NAME, train_local

    config = load_config(spec.base_job, cell_overrides(cell, spec, folders, out))
    started = time.time()
    summary = train_local(config, resume=True)
    if cell.setting == "pretrain":
        export_weights(out / cell.name / CHECKPOINT_NAME, out / cell.name / PRETRAIN_WEIGHTS)
    result = {
        "cell": cell.name,
        "setting": cell.setting,
        "method": cell.method,
        "variant": cell.variant,
        "fraction": cell.fraction,
        "seed": cell.seed,
        "config": config_to_dict(config),
        "summary": summary,
        "environment": run_environment(
            (config.data.train, config.data.unlabelled, config.data.val)
        ),
        "wall_seconds": time.time() - started,
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    text = json.dumps(result, indent=2, default=float)
    write_text_atomically(out / cell.name / "result.json", text)
    if cell.setting != "pretrain":
        evaluate_student(out / cell.name)
    return result


def pretrain_weights_ready(folder: Path) -> bool:
    """Whether the finished pretraining in ``folder`` can start its continuations: its
    weights are there, or are exported now from its checkpoint (a grid of an older omnipq).

    Without either (a fresh clone of a grid whose pretraining ran before weights were kept)
    the continuations cannot start on the same weights: say so, never start them from
    another pretraining."""
    from omnipq.training.checkpoint import export_weights
    from omnipq.training.local import CHECKPOINT_NAME

    if (folder / PRETRAIN_WEIGHTS).exists():
        return True
    if (folder / CHECKPOINT_NAME).exists():
        export_weights(folder / CHECKPOINT_NAME, folder / PRETRAIN_WEIGHTS)
        log.info("exported the weights of %s to %s", folder.name, PRETRAIN_WEIGHTS)
        return True
    log.error(
        "%s: finished, but neither %s nor %s is here: its continuations cannot start from "
        "the weights it was scored with. To run them from a new pretraining, move the folder "
        "away (and the continuations already run from the old one, which no longer pair).",
        folder,
        PRETRAIN_WEIGHTS,
        CHECKPOINT_NAME,
    )
    return False


@functools.cache
def folder_digest(folder: str) -> str:
    """sha256 of a dataset folder's scan files (names and bytes, in name order)."""
    digest = hashlib.sha256()
    for path in sorted(Path(folder).glob("*.npz")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def run_environment(data_folders: Iterable[str]) -> dict:
    """What a cell ran on: library versions, the CPU and the vector kernels torch picked on
    it, and digests of the datasets it read. A rerun on the same environment repeats the
    cell bit for bit; on another CPU or torch the float rounding differs, and 3000 steps
    turn that into another (equally valid) training: this record tells the two apart."""
    import platform

    import numpy
    import torch

    cpu = platform.processor()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "cpu": cpu,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "data_sha256": {folder: folder_digest(folder) for folder in data_folders if folder},
    }


def evaluate_student(cell_dir: Path) -> dict | None:
    """Score the student weights of a finished cell whose run had an EMA teacher (the grid's
    own number is the teacher's) and store them beside ``result.json``; None without one.

    The teacher averages the students of the whole continuation, so while the model is
    still improving it lags the student: both numbers are kept to tell the two apart.
    """
    from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
    from omnipq.training.data import read_validation_scans
    from omnipq.training.predict import evaluate_model

    checkpoint = cell_dir / "checkpoint.pt"
    if not checkpoint.exists() or not checkpoint_has_teacher(checkpoint):
        return None
    model, config = load_model_for_inference(checkpoint, "cpu", "student")
    scans, _ = read_validation_scans(config.data)
    result = evaluate_model(model, scans, config.model, config.eval).as_dict()
    write_text_atomically(cell_dir / STUDENT_EVAL, json.dumps(result, indent=2))
    return result


def _lock_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _lock_is_stale(path: Path) -> bool:
    """True when the lock's pid runs no more (a lock being written, without a pid yet, is
    not stale)."""
    pid = _lock_pid(path)
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        pass
    return False


@contextlib.contextmanager
def cell_lock(folder: Path):
    """An exclusive lock file, so two sittings never train the same cell at once.

    A lock left by a sitting that was killed (its pid no longer runs on this machine) is
    taken over: the cell resumes from its last checkpoint."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "running.lock"
    try:
        handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        if not _lock_is_stale(path):
            yield False
            return
        log.warning("%s: its sitting (pid %s) is gone; taking the cell over", path, _lock_pid(path))
        path.unlink(missing_ok=True)
        try:
            handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:  # another sitting took it over first
            yield False
            return
    try:
        os.write(handle, f"{os.getpid()}\n".encode())
        os.close(handle)
        yield True
    finally:
        path.unlink(missing_ok=True)


def run_experiment(args) -> int:
    spec = load_grid(args.grid)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_dir = Path(spec.results_dir) if spec.results_dir else out.parent
    if getattr(args, "students", False):
        for cell in selected_cells(spec, args.only):
            folder = out / cell.name
            if (folder / "result.json").exists() and not (folder / STUDENT_EVAL).exists():
                if evaluate_student(folder) is not None:
                    log.info("scored the student of %s", cell.name)
    elif not args.summarize:
        folders = ensure_datasets(spec)
        deadline = time.time() + args.max_hours * 3600
        for cell in selected_cells(spec, args.only):
            done = out / cell.name / "result.json"
            if done.exists():
                stored = json.loads(done.read_text())["config"]
                current = config_to_dict(
                    load_config(spec.base_job, cell_overrides(cell, spec, folders, out))
                )
                changed = [k for k in stale_keys(stored, current) if method_reads(cell.method, k)]
                if changed:
                    # Never overwrite a finished cell: a grid with other settings needs its
                    # own --out folder.
                    log.error(
                        "skip %s: finished with another config (%s differ); use another --out",
                        cell.name,
                        ", ".join(changed),
                    )
                else:
                    log.info("skip %s (finished)", cell.name)
                continue
            if time.time() > deadline:
                log.info("time budget of this sitting is spent; rerun to continue")
                break
            if cell.setting != "pretrain" and spec.pretrain_steps > 0:
                if not (out / cell.pretrain.name / "result.json").exists():
                    log.info("skip %s (its pretrain cell is not finished)", cell.name)
                    continue
                if not pretrain_weights_ready(out / cell.pretrain.name):
                    log.info("skip %s (its pretrained weights are missing)", cell.name)
                    continue
            with cell_lock(out / cell.name) as acquired:
                if not acquired:
                    log.info("skip %s (another sitting is running it)", cell.name)
                    continue
                log.info("cell %s", cell.name)
                result = run_cell(cell, spec, folders, out)
            log.info("cell %s: F1 %.3f", cell.name, final_f1(result))
            write_summary(out, spec, results_dir)
    table = write_summary(out, spec, results_dir)
    print(markdown_tables(table, spec))
    return 0
