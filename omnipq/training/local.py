"""The local single-process training loop (``omnipq train``). Never imports Ray.

Read top to bottom: seed, data, state, (resume), loop {step, log, eval, checkpoint},
final checkpoint + eval + ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from omnipq.atomic import write_text_atomically
from omnipq.config import JobConfig, load_job, uses_gmf
from omnipq.data.synth import ensure_synthetic_data
from omnipq.monitoring.sink import MetricsSink, NullSink
from omnipq.semi.refiner import (
    BANK_CHECKPOINT_KEY,
    PENDING_CHECKPOINT_KEY,
    InProcessRefiner,
    PseudoLabelBank,
    ScheduledRefiner,
)
from omnipq.training.checkpoint import (
    initialize_from_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from omnipq.training.data import LocalData, StepInputStream, load_local_data
from omnipq.training.predict import evaluate_model
from omnipq.training.records import EvalResult
from omnipq.training.state import (
    TrainState,
    build_train_state,
    resolve_device,
    seed_everything,
    step_generator,
)
from omnipq.training.step import SYNC_REFIT_TIMEOUT_S, train_step

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
# The checkpoint's ``extra`` key of the in-process refits' RNG state (the bank's labels and
# the scheduled refits not yet due have theirs in omnipq.semi.refiner).
GMF_GENERATOR = "gmf_generator"


def _write_line(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _drop_lines_after(path: Path, step: int) -> int:
    """Keep the log a resume from ``step``'s checkpoint would have written: the train lines
    of steps before ``step`` and the eval lines up to it (a step's eval is written before its
    checkpoint). Lines past it came from a run that stopped between checkpoints; the resumed
    run logs those steps again. A line that is not JSON (a write cut short by a crash or a
    full disk) is dropped with a warning. Returns how many lines were dropped."""
    if not path.exists():
        return 0
    text = path.read_text()
    lines = text.splitlines()
    kept = []
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s: line %d is not JSON (a write cut short?); dropped", path, number)
            continue
        last = step - 1 if record.get("kind") == "train" else step
        if record.get("step", -1) <= last:
            kept.append(line)
    # A whole last record without its newline is rewritten too: the next line would join it.
    if len(kept) < len(lines) or (text and not text.endswith("\n")):
        write_text_atomically(path, "".join(x + "\n" for x in kept))
    return len(lines) - len(kept)


def _evaluate(state: TrainState, data: LocalData, config: JobConfig) -> EvalResult | None:
    """The layout metric on ``data.val`` of the EMA teacher when there is one (as the Ray
    trainer does), else of the student."""
    if not data.val:
        return None
    model = state.teacher if state.teacher is not None else state.student_module
    return evaluate_model(model, data.val, config.model, config.eval, config.train.batch_size)


@dataclass
class LocalGmf:
    """The GMF parts of a local run.

    Fields:
        refiner: what the step submits to: ``computer`` itself, or ``computer`` behind a
            ``ScheduledRefiner`` (asynchronous mode with ``semi.gmf_delivery_lag`` > 0).
        computer: the in-process refiner, whose generator state the checkpoint keeps.
        bank: the latest label per scan (an asynchronous step uses labels of earlier steps;
            a synchronous one its own only, but its bank is kept all the same, so that a
            resumed run's state is the uninterrupted one's).
    """

    refiner: InProcessRefiner | ScheduledRefiner
    computer: InProcessRefiner
    bank: PseudoLabelBank
    asynchronous: bool

    def _needed_keys(self) -> list[str]:
        """The keys without which a resume differs from the uninterrupted run: a synchronous
        step reads only the labels it refitted itself, so its bank is kept but not needed."""
        keys = [GMF_GENERATOR] + ([BANK_CHECKPOINT_KEY] if self.asynchronous else [])
        if isinstance(self.refiner, ScheduledRefiner):
            keys.append(PENDING_CHECKPOINT_KEY)
        return keys

    def state(self) -> dict:
        """The checkpoint's ``extra`` entries that make a resume refit and label exactly as
        the uninterrupted run."""
        out = {
            GMF_GENERATOR: self.computer.generator_state(),
            BANK_CHECKPOINT_KEY: self.bank.state(),
        }
        if isinstance(self.refiner, ScheduledRefiner):
            out[PENDING_CHECKPOINT_KEY] = self.refiner.pending_state()
        return out

    def restore(self, extra: dict, path: Path, step: int) -> None:
        """Take back :meth:`state`; warns of what a checkpoint written before it lacks."""
        missing = [key for key in self._needed_keys() if key not in extra]
        if GMF_GENERATOR in extra:
            self.computer.restore_generator(extra[GMF_GENERATOR])
        if BANK_CHECKPOINT_KEY in extra:
            self.bank.restore(extra[BANK_CHECKPOINT_KEY])
        if PENDING_CHECKPOINT_KEY in extra and isinstance(self.refiner, ScheduledRefiner):
            self.refiner.restore_pending(extra[PENDING_CHECKPOINT_KEY])
        if missing:
            log.warning(
                "%s holds no %s: the refits and pseudo-labels after step %d differ from an "
                "uninterrupted run's",
                path,
                " or ".join(missing),
                step,
            )


def _build_gmf(config: JobConfig) -> LocalGmf | None:
    if not uses_gmf(config.semi.method):
        return None
    computer = InProcessRefiner(config.semi, seed=config.train.seed)
    refiner: InProcessRefiner | ScheduledRefiner = computer
    if config.semi.gmf_async and config.semi.gmf_delivery_lag > 0:
        refiner = ScheduledRefiner(computer, config.semi.gmf_delivery_lag, SYNC_REFIT_TIMEOUT_S)
    return LocalGmf(refiner, computer, PseudoLabelBank(), config.semi.gmf_async)


class RunExistsError(ValueError):
    """A fresh training asked for in a run folder that holds another run's checkpoint."""


def train_local(
    config: JobConfig,
    resume: bool,
    sink: MetricsSink | None = None,
    max_steps_this_run: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Train ``config`` in this process; returns the run summary (also ``<run_dir>/metrics.json``).

    Args:
        resume: continue from ``<run_dir>/checkpoint.pt`` when it exists (an exact
            continuation: the data stream and step RNG are functions of the step, and the
            checkpoint holds the weights, optimizer, schedule and torch RNG).
        max_steps_this_run: stop (with a checkpoint, as if interrupted) after this many
            steps; None runs to ``train.num_steps``.
        overwrite: without ``resume``, start again over a run folder that already holds a
            checkpoint (its log and checkpoint are replaced); otherwise that is refused, so
            a forgotten ``--resume`` does not erase a long run.
    """
    if sink is None and config.train.metrics_port > 0:
        from omnipq.monitoring.prometheus import PrometheusSink

        sink = PrometheusSink(port=config.train.metrics_port)
        log.info("Prometheus metrics on http://127.0.0.1:%d/metrics", config.train.metrics_port)
    sink = sink or NullSink()
    train = config.train
    seed_everything(train.seed)
    if train.num_threads > 0:
        torch.set_num_threads(train.num_threads)
    device = resolve_device(train.device)
    run_dir = config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    metrics_path = run_dir / "metrics.jsonl"
    if not resume and not overwrite and checkpoint_path.exists():
        raise RunExistsError(
            f"{run_dir} already holds a run ({checkpoint_path}): pass --resume to continue "
            "it, --overwrite to start it again, or set run.name for a new one"
        )

    data = load_local_data(config, progress=progress)
    state = build_train_state(config, device)
    gmf = _build_gmf(config)
    refiner, bank = (gmf.refiner, gmf.bank) if gmf is not None else (None, None)
    resumed_from = None
    if resume and checkpoint_path.exists():
        extra = load_checkpoint(checkpoint_path, state)
        resumed_from = state.step
        if gmf is not None:
            gmf.restore(extra, checkpoint_path, state.step)
        dropped = _drop_lines_after(metrics_path, state.step)
        log.info(
            "resumed %s at step %d (%d log lines past it dropped)",
            checkpoint_path,
            state.step,
            dropped,
        )
    else:
        if train.init_checkpoint:  # read before the run's own checkpoint may go below
            initialize_from_checkpoint(train.init_checkpoint, state)
            log.info("initialised from %s", train.init_checkpoint)
        # A new run (or --overwrite): the old log and checkpoint go together, so a crash
        # before the first checkpoint cannot leave a later --resume the old run without
        # its log.
        metrics_path.unlink(missing_ok=True)
        checkpoint_path.unlink(missing_ok=True)
    stream = StepInputStream.from_config(data, config, start_step=state.step)

    stop_at = train.num_steps
    if max_steps_this_run is not None:
        stop_at = min(stop_at, state.step + max_steps_this_run)
    started = time.perf_counter()
    first_step = state.step
    totals = {"requested": 0, "accepted": 0, "missed": 0}
    skipped_updates = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=train.num_steps, initial=state.step, desc=config.run.name, unit="step")
    try:
        while state.step < stop_at:
            waited = time.perf_counter()
            inputs = next(stream)
            step_started = time.perf_counter()
            metrics = train_step(
                state, inputs, config, refiner, bank, step_generator(train.seed, state.step)
            )
            step_seconds = time.perf_counter() - step_started
            data_seconds = step_started - waited
            sink.observe_step(metrics, step_seconds, data_seconds)
            if refiner is not None:
                sink.observe_gmf(refiner.queue_depth, refiner.take_latencies())
            totals["requested"] += metrics.pseudo_labels_requested
            totals["accepted"] += metrics.pseudo_labels_accepted
            totals["missed"] += metrics.pseudo_labels_missed
            skipped_updates += metrics.update_skipped
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{metrics.loss:.3f}")
            if train.log_every > 0 and state.step % train.log_every == 0:
                _write_line(
                    metrics_path,
                    {
                        "kind": "train",
                        **metrics.as_dict(),
                        "step_seconds": step_seconds,
                        "data_seconds": data_seconds,
                    },
                )
            if (
                train.eval_every > 0
                and state.step % train.eval_every == 0
                and state.step < train.num_steps
            ):
                result = _evaluate(state, data, config)
                if result is not None:
                    _write_line(
                        metrics_path, {"kind": "eval", "step": state.step, **result.as_dict()}
                    )
            if train.checkpoint_every > 0 and state.step % train.checkpoint_every == 0:
                _checkpoint(checkpoint_path, state, sink, gmf)
        seconds = time.perf_counter() - started
        _checkpoint(checkpoint_path, state, sink, gmf)  # before close: it holds the refits due
    finally:
        stream.close()
        if bar is not None:
            bar.close()
        if refiner is not None:
            refiner.close()
    steps_run = state.step - first_step
    scans_per_step = stream.batch_size + stream.num_unlabelled
    summary = {
        "run": config.run.name,
        "method": config.semi.method,
        "gmf_mode": ("async" if config.semi.gmf_async else "sync")
        if uses_gmf(config.semi.method)
        else None,
        "steps": state.step,
        "steps_this_run": steps_run,
        "finished": state.step >= train.num_steps,
        "resumed_from": resumed_from,
        "seconds": seconds,
        "scans_per_second": steps_run * scans_per_step / seconds if seconds > 0 else 0.0,
        "num_labelled": len(data.labelled),
        "num_unlabelled": len(data.unlabelled),
        "num_val": len(data.val),
        "num_bad_files": data.num_bad_files,
        "bad_files": [f"{path}: {problem}" for path, problem in data.bad_files],
        "pseudo_labels": totals,
        "skipped_updates": skipped_updates,  # steps of this run with NaN or inf gradients
        "device": str(device),
        "eval_weights": "teacher" if state.teacher is not None else "student",
    }
    if summary["finished"]:
        result = _evaluate(state, data, config)
        summary["final_eval"] = None if result is None else result.as_dict()
        if result is not None:
            _write_line(metrics_path, {"kind": "eval", "step": state.step, **result.as_dict()})
    write_text_atomically(run_dir / "metrics.json", json.dumps(summary, indent=2))
    return summary


def _checkpoint(path: Path, state: TrainState, sink: MetricsSink, gmf: LocalGmf | None) -> None:
    started = time.perf_counter()
    # The data position is the step (the stream is a function of it); stored for readers.
    extra: dict = {"data_step": state.step}
    if gmf is not None:
        extra |= gmf.state()
    save_checkpoint(path, state, extra=extra)
    sink.observe_checkpoint(time.perf_counter() - started)


# ---------------------------------------------------------------- CLI


def run_train(args: argparse.Namespace) -> int:
    """``omnipq train --config jobs/X.toml [--resume | --overwrite] [--set section.key=value]``."""
    # The same job files as ``python -m omnipq.job``: their [synthesize] folders are
    # generated here too when missing.
    config, specs = load_job(args.config, list(getattr(args, "set", []) or []))
    ensure_synthetic_data(config.data, specs)
    summary = train_local(
        config, resume=bool(args.resume), overwrite=bool(getattr(args, "overwrite", False))
    )
    print(json.dumps({k: v for k, v in summary.items() if k != "bad_files"}, indent=2))
    return 0
