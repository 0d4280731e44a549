"""The resumable experiment grid of the paper's Tables 1-5, on the embedded benchmark.

A *cell* is one training run (setting x method x label fraction x seed). As in
the released Omni-PQ recipe, every method starts from one supervised checkpoint
per (fraction, seed) (the ``pretrain`` cell, ``pretrain_steps`` steps on the
labelled scans), then trains ``num_steps`` more steps; the supervised baseline
is the same continuation without unlabelled data, so all methods see the same
number of labelled steps. Each
finished cell is stored as ``<out>/<cell>/result.json`` with its full config and
its final validation metrics; a rerun skips finished cells, so the grid can be
computed in several sittings (``--max-hours`` bounds one sitting).

Settings:
- ``semi``: labelled = first int(N p) sorted ids of the synthetic scannet-like
  train split, unlabelled = the rest, test on the scannet-like val split.
- ``omni``: labelled = all of the scannet-like train split, unlabelled = the
  arkit-like train split, test on the arkit-like val split.
- ``ablation``: the 10 % semi cell with one component changed (plain Mean
  Teacher, fixed epsilon filter, transforms off). An ablation named in the grid's
  ``controls`` (the EMA teacher without unlabelled scans) runs at every label
  fraction and joins each row's table as a column: the reference that tells what
  the unlabelled scans add from what the teacher's averaging alone gives.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import statistics
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from omnipq.config import (
    config_to_dict,
    load_config,
    merge_dicts,
    uses_gmf,
    uses_qmt,
    uses_unlabelled,
)

log = logging.getLogger(__name__)

METHODS = ("supervised", "qmt", "gmf", "qmt_gmf")
NO_AUGMENT = {"flip": False, "rotate": False, "scale": False}
# The test-time refit as the pseudo-label: extent rule, three steps on the quad grown by 0.5 m.
GROWN_REFIT = {"gmf_size_rule": "extent", "gmf_refit_steps": 3, "gmf_reach": 0.5}
ABLATIONS = {
    # name: (method, overrides) -- Tables 3-5 of the paper
    "mt_plain": ("qmt", {"semi": {"qmt_plain": True}}),
    "gmf_fixed_epsilon": ("gmf", {"semi": {"gmf_filter": "fixed"}}),
    # Not in the paper: GMF with the extent re-estimation (semi.gmf.extent_quads_from_points).
    "gmf_extent": ("gmf", {"semi": {"gmf_size_rule": "extent"}}),
    # Not in the paper: QMT + GMF with the test-time refit as the pseudo-label (extent rule,
    # three steps on the quad grown by 0.5 m), which can grow a teacher quad to its wall.
    "qmt_gmf_grow": ("qmt_gmf", {"semi": GROWN_REFIT}),
    # Not in the paper: qmt_gmf_grow refitting the teacher's best quad of each scene instead
    # of a uniform draw above the score threshold (semi.gmf_pick; the paper does not say
    # which quad; benchmarks/pseudo_label_quality.py --pick measures both picks).
    "qmt_gmf_grow_best": ("qmt_gmf", {"semi": {**GROWN_REFIT, "gmf_pick": "best"}}),
    # Not in the paper: QMT + GMF with 10x the paper's weights (0.5 and 5e-3); at the paper's
    # weights the two terms carry ~1.2 % and ~0.13 % of the loss here
    # (benchmarks/loss_shares.py on the long10 cells).
    "qmt_gmf_strong": ("qmt_gmf", {"semi": {"qmt_weight": 0.5, "gmf_weight": 5e-3}}),
    # Not in the paper: the supervised continuation with an EMA teacher that is scored, no
    # unlabelled scan anywhere; what the teachers' averaging alone gives (long10_analysis.md).
    "ema_control": ("supervised_ema", {}),
    "qmt_gmf_no_transforms": ("qmt_gmf", {"data": {"augment": NO_AUGMENT}}),
    # The control of the transforms ablation: one T per scene serves the labelled scans'
    # augmentation and the teacher-student pair (``train_step``), so switching the
    # transforms off also stops augmenting the labelled scans. This is ema_control with the
    # labelled scans unaugmented, the reference qmt_gmf_no_transforms is paired with.
    "ema_control_no_augment": ("supervised_ema", {"data": {"augment": NO_AUGMENT}}),
    # ema_control again from the same checkpoint with another random stream (batches, FPS
    # samples, transforms; every seed's cell uses train.seed 1000): its difference to
    # ema_control is the run-to-run noise of one continuation, the floor of every paired
    # difference of the tables.
    "ema_control_restream": ("supervised_ema", {"train": {"seed": 1000}}),
}
# Ablations listed against one control of their own in the matched-control table:
# variant -> control.
MATCHED_CONTROLS = {
    "qmt_gmf_no_transforms": "ema_control_no_augment",
    "ema_control_restream": "ema_control",
}


@dataclass(frozen=True)
class GridSpec:
    """What to run; read from a grid TOML file (see ``benchmarks/grids/``)."""

    base_job: str
    num_steps: int
    pretrain_steps: int
    seeds: tuple[int, ...]
    fractions: tuple[float, ...]
    methods: tuple[str, ...]
    omni_methods: tuple[str, ...]
    ablations: tuple[str, ...]
    ablation_fraction: float
    data_root: str
    data_seed: int
    num_scannet_train: int
    num_scannet_val: int
    num_arkit_train: int
    num_arkit_val: int
    overrides: dict = field(default_factory=dict)
    # The learning rates of every cell that continues a pretrain checkpoint, as a multiple
    # of the base job's: 1.0 restarts the cosine schedule at the pretraining rates.
    continuation_lr_scale: float = 1.0
    # Where semi.json / semi.md / the plot go (empty: the folder above the cells folder).
    results_dir: str = ""
    # Ablations that also run at every label fraction, as a column of each row.
    controls: tuple[str, ...] = ()


@dataclass(frozen=True)
class Cell:
    setting: str  # semi | omni | ablation | pretrain
    method: str
    fraction: float
    seed: int
    variant: str = ""  # ablation name

    @property
    def name(self) -> str:
        label = self.variant or self.method
        return f"{self.setting}-{label}-p{self.fraction:g}-s{self.seed}"

    @property
    def pretrain(self) -> Cell:
        """The supervised run this cell starts from (omni shares the 100 % one)."""
        return Cell("pretrain", "supervised", self.fraction, self.seed)


def load_grid(path: str | Path) -> GridSpec:
    values = tomllib.loads(Path(path).read_text())
    grid, data = values.get("grid", {}), values.get("data", {})
    for name in [*grid.get("ablations", ()), *grid.get("controls", ())]:
        if name not in ABLATIONS:
            raise ValueError(f"{path}: unknown ablation {name!r} (known: {', '.join(ABLATIONS)})")
    return GridSpec(
        base_job=grid["base_job"],
        num_steps=int(grid["num_steps"]),
        pretrain_steps=int(grid.get("pretrain_steps", 0)),
        seeds=tuple(grid.get("seeds", [0, 1, 2])),
        fractions=tuple(float(f) for f in grid.get("fractions", [0.1])),
        methods=tuple(grid.get("methods", METHODS)),
        omni_methods=tuple(grid.get("omni_methods", ("supervised", "qmt_gmf"))),
        ablations=tuple(grid.get("ablations", ())),
        ablation_fraction=float(grid.get("ablation_fraction", 0.1)),
        data_root=data.get("root", "data/experiments"),
        data_seed=int(data.get("seed", 1000)),
        num_scannet_train=int(data.get("num_scannet_train", 200)),
        num_scannet_val=int(data.get("num_scannet_val", 50)),
        num_arkit_train=int(data.get("num_arkit_train", 200)),
        num_arkit_val=int(data.get("num_arkit_val", 50)),
        overrides=values.get("overrides", {}),
        continuation_lr_scale=float(grid.get("continuation_lr_scale", 1.0)),
        results_dir=str(grid.get("results_dir", "")),
        controls=tuple(grid.get("controls", ())),
    )


def grid_cells(spec: GridSpec) -> list[Cell]:
    """The cells in the order they should be computed: the 10 % row and omni first, each
    preceded by the pretrain cell it starts from."""
    ordered: list[Cell] = []
    for cell in _method_cells(spec):
        if spec.pretrain_steps > 0 and cell.pretrain not in ordered:
            ordered.append(cell.pretrain)
        ordered.append(cell)
    return ordered


def _method_cells(spec: GridSpec) -> list[Cell]:
    priority = sorted(spec.fractions, key=lambda f: (abs(f - 0.1) > 1e-9, f))
    cells: list[Cell] = []
    # Seed by seed, so that one sitting already gives a complete first row and omni row.
    for seed in spec.seeds:
        cells += [Cell("semi", m, priority[0], seed) for m in spec.methods]
        cells += [Cell("omni", m, 1.0, seed) for m in spec.omni_methods]
    for fraction in priority[1:]:
        cells += [Cell("semi", m, fraction, s) for s in spec.seeds for m in spec.methods]
    for name in spec.ablations:
        method, _ = ABLATIONS[name]
        cells += [Cell("ablation", method, spec.ablation_fraction, s, name) for s in spec.seeds]
    for name in spec.controls:
        method, _ = ABLATIONS[name]
        controls = [Cell("ablation", method, f, s, name) for s in spec.seeds for f in priority]
        cells += [c for c in controls if c not in cells]
    return cells


def dataset_folders(spec: GridSpec) -> dict[str, str]:
    root = Path(spec.data_root)
    return {
        "scannet_train": str(root / "synth-scannet" / "train"),
        "scannet_val": str(root / "synth-scannet" / "val"),
        "arkit_train": str(root / "synth-arkit" / "train"),
        "arkit_val": str(root / "synth-arkit" / "val"),
    }


def ensure_datasets(spec: GridSpec) -> dict[str, str]:
    """Generate the benchmark splits if missing or made from other domain statistics than
    today's (deterministic per ``data.seed``; the folder's ``synth.json`` says what made it)."""
    from omnipq.data.synth import SYNTH_MANIFEST, synth_manifest, synthesize_dataset

    folders = dataset_folders(spec)
    plan = {
        "scannet_train": ("scannet", spec.num_scannet_train, spec.data_seed),
        "scannet_val": ("scannet", spec.num_scannet_val, spec.data_seed + 1),
        "arkit_train": ("arkit", spec.num_arkit_train, spec.data_seed + 2),
        "arkit_val": ("arkit", spec.num_arkit_val, spec.data_seed + 3),
    }
    for key, (domain, count, seed) in plan.items():
        folder = Path(folders[key])
        manifest = folder / SYNTH_MANIFEST
        if folder.is_dir() and len(list(folder.glob("*.npz"))) >= count:
            if not manifest.exists():
                log.warning(
                    "%s: no %s (an older omnipq made it); regenerating", folder, manifest.name
                )
            else:
                stored = json.loads(manifest.read_text())
                stored.pop("num_scans", None)
                if stored == synth_manifest(domain, seed):
                    continue
                log.warning("%s: made from other %s statistics; regenerating", folder, domain)
        log.info("generating %d %s scans into %s", count, domain, folder)
        synthesize_dataset(domain, count, seed, str(folder), progress=False)
    return folders


def cell_overrides(cell: Cell, spec: GridSpec, folders: dict[str, str], out: Path) -> dict:
    """The job-file overrides that turn the base job into this cell."""
    if cell.setting == "omni":
        data = {
            "train": folders["scannet_train"],
            # The arkit-like pool only where the method reads unlabelled scans (not the
            # labelled-only row nor its EMA control).
            "unlabelled": folders["arkit_train"] if uses_unlabelled(cell.method) else "",
            "val": folders["arkit_val"],
            "labelled_fraction": 1.0,
        }
    else:
        data = {
            "train": folders["scannet_train"],
            "unlabelled": "",
            "val": folders["scannet_val"],
            "labelled_fraction": cell.fraction,
        }
    train = {"seed": cell.seed, "num_steps": spec.num_steps}
    if cell.setting == "pretrain":
        train["num_steps"] = spec.pretrain_steps
    elif spec.pretrain_steps > 0:
        train["init_checkpoint"] = str(out / cell.pretrain.name / PRETRAIN_WEIGHTS)
    overrides = {
        "run": {"name": cell.name, "out_dir": str(out)},
        "data": data,
        "semi": {"method": cell.method},
        "train": train,
    }
    overrides = merge_dicts(overrides, spec.overrides)
    if cell.variant:
        overrides = merge_dicts(overrides, ABLATIONS[cell.variant][1])
    if cell.setting != "pretrain" and spec.pretrain_steps > 0 and spec.continuation_lr_scale != 1:
        optim = load_config(spec.base_job, overrides).optim
        scale = spec.continuation_lr_scale
        overrides = merge_dicts(
            overrides, {"optim": {"lr": optim.lr * scale, "decoder_lr": optim.decoder_lr * scale}}
        )
    return overrides


# Where a cell ran and where its start point lay, not what it ran: a finished cell moved into
# another grid's folder ran the same training (its pretraining is identified by that cell's
# own config).
_PLACE_KEYS = {"run", "train.init_checkpoint"}


def stale_keys(stored: dict, current: dict, prefix: str = "") -> list[str]:
    """The dotted config keys whose values differ between a finished cell and its spec now.

    Keys of only one side are not compared: a field added to the config since the cell ran
    has a default that keeps the old behaviour. Nor are the ``_PLACE_KEYS``."""
    keys = []
    for key in sorted(set(stored) & set(current)):
        if prefix + key in _PLACE_KEYS:
            continue
        a, b = stored.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += stale_keys(a, b, f"{prefix}{key}.")
        elif a != b and not (isinstance(a, list | tuple) and list(a) == list(b or [])):
            keys.append(prefix + key)
    return keys


def method_reads(method: str, key: str) -> bool:
    """Whether a run of ``method`` reads the dotted config ``key``.

    GMF's settings do not touch a run without GMF, nor QMT's a run without QMT, so a grid
    that changes only those reuses such finished cells (its pretrainings, its EMA
    controls) instead of refusing them as run with another config.
    """
    if key.startswith("semi.gmf_"):
        return uses_gmf(method)
    if key.startswith("semi.qmt_"):
        return uses_qmt(method)
    if key == "semi.unlabelled_per_batch":
        return uses_unlabelled(method)
    return True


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
    path = out / cell.name / "result.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=float))
    tmp.replace(path)
    if cell.setting != "pretrain":
        evaluate_student(out / cell.name)
    return result


STUDENT_EVAL = "student_eval.json"
# A finished pretraining's weights, kept (and committed) beside its result: its continuations
# start from them. Its checkpoint.pt (3x the size, with the optimizer state) is not kept.
PRETRAIN_WEIGHTS = "weights.pt"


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
    from omnipq.data.store import read_folder
    from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
    from omnipq.training.data import validation_scans
    from omnipq.training.predict import evaluate_model

    checkpoint = cell_dir / "checkpoint.pt"
    if not checkpoint.exists() or not checkpoint_has_teacher(checkpoint):
        return None
    model, config = load_model_for_inference(checkpoint, "cpu", "student")
    scans = validation_scans(read_folder(config.data.val).scans, config.data)
    result = evaluate_model(model, scans, config.model, config.eval).as_dict()
    path = cell_dir / STUDENT_EVAL
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(path)
    return result


def load_results(out: Path) -> list[dict]:
    """Every finished cell's ``result.json``, with ``student_eval`` added where stored."""
    results = []
    for path in sorted(out.glob("*/result.json")):
        result = json.loads(path.read_text())
        student = path.parent / STUDENT_EVAL
        if student.exists():
            result["student_eval"] = json.loads(student.read_text())
        results.append(result)
    return results


def final_f1(result: dict, key: str = "f1") -> float:
    return float(result["summary"]["final_eval"][key])


def _student_f1(result: dict) -> float | None:
    if result["method"] == "supervised":
        return final_f1(result)
    student = result.get("student_eval")
    return None if student is None else float(student["f1"])


def table_key(method: str) -> str:
    """The name of a method's column in ``semi.json`` (the supervised run is the baseline)."""
    return "baseline" if method == "supervised" else method


def summarize(results: list[dict], spec: GridSpec) -> dict:
    """The machine-readable table (``benchmarks/results/semi.json``): ``{"fractions":
    {"0.1": {"baseline": [f1 per seed], "qmt": [...], ...}}, "omni": {"labelled_only": [...],
    "qmt_gmf": [...]}, ...}`` with F1 as a fraction."""
    table: dict = {
        "fractions": {},
        "omni": {},
        "ablations": {},
        "strict": {"fractions": {}},
        "by_seed": {},  # fraction -> method -> seed -> F1, for differences paired by seed
        "omni_by_seed": {},  # method -> seed -> F1, likewise for the omni row
        # The same cells scored with the student weights (the baseline has no teacher: its
        # own F1); only cells whose student was scored (``evaluate_student``).
        "student": {"fractions": {}, "omni": {}, "ablations": {}, "omni_by_seed": {}},
    }
    for r in results:
        key = f"{r['fraction']:g}"
        if r["setting"] == "semi":
            _add_to_row(table, key, table_key(r["method"]), r)
        elif r["setting"] == "pretrain":
            continue
        elif r["setting"] == "omni":
            name = "labelled_only" if r["method"] == "supervised" else r["method"]
            table["omni"].setdefault(name, []).append(final_f1(r))
            table["omni_by_seed"].setdefault(name, {})[str(r["seed"])] = final_f1(r)
            student = _student_f1(r)
            if student is not None:
                table["student"]["omni"].setdefault(name, []).append(student)
                table["student"]["omni_by_seed"].setdefault(name, {})[str(r["seed"])] = student
        else:
            if abs(r["fraction"] - spec.ablation_fraction) < 1e-9:
                table["ablations"].setdefault(r["variant"], []).append(final_f1(r))
                student = _student_f1(r)
                if student is not None:
                    table["student"]["ablations"].setdefault(r["variant"], []).append(student)
            if r["variant"] in spec.controls:
                _add_to_row(table, key, r["variant"], r)
            else:
                # Also paired by seed with the baseline of the ablation's fraction: every
                # variant continues the same pretrained checkpoint of its seed.
                by_seed = table["by_seed"].setdefault(key, {})
                by_seed.setdefault(r["variant"], {})[str(r["seed"])] = final_f1(r)
    table["num_steps"] = spec.num_steps
    table["pretrain_steps"] = spec.pretrain_steps
    return table


def _add_to_row(table: dict, key: str, name: str, result: dict) -> None:
    """One cell into its label fraction's row under ``name``: its F1, strict F1, per-seed F1
    (for the paired differences) and its student's F1."""
    f1 = final_f1(result)
    table["fractions"].setdefault(key, {}).setdefault(name, []).append(f1)
    strict = table["strict"]["fractions"].setdefault(key, {})
    strict.setdefault(name, []).append(final_f1(result, "strict_f1"))
    table["by_seed"].setdefault(key, {}).setdefault(name, {})[str(result["seed"])] = f1
    student = _student_f1(result)
    if student is not None:
        row = table["student"]["fractions"].setdefault(key, {})
        row.setdefault(name, []).append(student)


def _cell_text(values: list[float]) -> str:
    if not values:
        return "-"
    median = statistics.median(values)
    if len(values) == 1:
        return f"{100 * median:.1f} (n=1)"  # one seed has no spread to show
    spread = (max(values) - min(values)) / 2
    return f"{100 * median:.1f} ± {100 * spread:.1f} (n={len(values)})"


def paired_differences(
    table: dict, reference: str = "baseline", omni: bool = False
) -> list[tuple[str, str, list[tuple[str, float]]]]:
    """(fraction, method, [(seed, F1 - reference F1)]) for every method and seed that has a
    ``reference`` cell (a method or ablation of the row) of the same seed; with ``omni``
    the omni row's (its fraction given as "omni", its baseline called labelled_only)."""
    rows = {"omni": table.get("omni_by_seed", {})} if omni else table.get("by_seed", {})
    out = []
    for key in rows if omni else sorted(rows, key=float):
        row = rows[key]
        base = row.get(reference, {})
        for method, per_seed in sorted(row.items()):
            if method in ("baseline", "labelled_only", reference):
                continue
            diffs = [
                (seed, f1 - base[seed]) for seed, f1 in sorted(per_seed.items()) if seed in base
            ]
            if diffs:
                out.append((key, method, diffs))
    return out


def _seed_text(diffs: list[tuple[str, float]]) -> str:
    return ", ".join(f"s{seed}: {100 * d:+.1f}" for seed, d in diffs)


def _mean_text(diffs: list[tuple[str, float]]) -> str:
    return f"{100 * sum(d for _, d in diffs) / len(diffs):+.1f}"


def _columns(spec: GridSpec) -> tuple[str, ...]:
    """The columns of the per-fraction tables: the methods, then the controls."""
    return spec.methods + spec.controls


def _fraction_rows(fractions: dict, spec: GridSpec) -> list[str]:
    """One markdown row per label fraction: each method's F1 over seeds."""
    return [
        f"| {float(key) * 100:g} % | "
        + " | ".join(_cell_text(fractions[key].get(table_key(m), [])) for m in _columns(spec))
        + " |"
        for key in sorted(fractions, key=float)
    ]


def markdown_tables(table: dict, spec: GridSpec) -> str:
    lines = [
        f"F1 (%) under the standard protocol on the held-out val split; median over seeds ± half "
        f"the range; {spec.pretrain_steps} supervised pretraining steps, then {spec.num_steps} "
        "steps per method. Cells of other n are medians over other seeds: compare methods "
        "by the paired differences below.",
    ]
    if table["fractions"]:  # an omni-only grid has no fraction rows
        lines += ["", "| labelled | " + " | ".join(_columns(spec)) + " |"]
        lines += ["|---|" + "---|" * len(_columns(spec))]
        lines += _fraction_rows(table["fractions"], spec)
    student = table.get("student", {})
    # Only where some method has a teacher (the baseline's student row is its own F1).
    if any(set(row) - {"baseline"} for row in student.get("fractions", {}).values()):
        lines += [
            "",
            "The same cells scored with the student weights (the numbers above are the EMA "
            "teacher's for qmt, gmf and qmt_gmf):",
            "",
            "| labelled | " + " | ".join(_columns(spec)) + " |",
            "|---|" + "---|" * len(_columns(spec)),
        ]
        lines += _fraction_rows(student["fractions"], spec)
    references = {
        "baseline": "Difference to the baseline in F1 points, paired by seed (every method of a "
        "seed continues the same pretrained checkpoint, so this removes the pretraining spread):",
        "ema_control": "Difference to ema_control (the baseline's own training with an EMA "
        "teacher, no unlabelled scan): what the unlabelled scans add beyond the averaging:",
    }
    for reference, title in references.items():
        paired = paired_differences(table, reference)
        if not paired:
            continue
        lines += ["", title, "", "| labelled | method | per seed | mean |", "|---|---|---|---|"]
        lines += [
            f"| {float(key) * 100:g} % | {method} | {_seed_text(diffs)} | {_mean_text(diffs)} |"
            for key, method, diffs in paired
        ]
    controlled = [
        (key, method, diffs)
        for variant, control in MATCHED_CONTROLS.items()
        for key, method, diffs in paired_differences(table, control)
        if method == variant
    ]
    if controlled:
        lines += [
            "",
            "Difference to each ablation's matched control (the same training without the "
            "unlabelled scans; for qmt_gmf_no_transforms, ema_control with the labelled scans "
            "unaugmented too; for ema_control_restream, ema_control itself, so its row is the "
            "run-to-run noise of one continuation):",
            "",
            "| labelled | method | control | per seed | mean |",
            "|---|---|---|---|---|",
        ]
        lines += [
            f"| {float(key) * 100:g} % | {method} | {MATCHED_CONTROLS[method]} "
            f"| {_seed_text(diffs)} "
            f"| {_mean_text(diffs)} |"
            for key, method, diffs in controlled
        ]
    if table["omni"]:
        lines += [
            "",
            "Omni-supervised (labelled scannet-like, unlabelled arkit-like, test arkit-like):",
            "",
        ]
        lines += ["| method | F1 |", "|---|---|"]
        omni_student = table.get("student", {}).get("omni", {})
        lines += [
            f"| {k} | {_cell_text(v)} (student: {_cell_text(omni_student.get(k, []))}) |"
            for k, v in table["omni"].items()
        ]
        omni_references = {
            "labelled_only": "Omni, difference to labelled_only in F1 points, paired by seed:",
            "supervised_ema": "Omni, difference to supervised_ema (labelled_only's training "
            "with an EMA teacher, no arkit-like scan): what the unlabelled domain adds:",
        }
        for reference, title in omni_references.items():
            paired = paired_differences(table, reference, omni=True)
            if paired:
                lines += ["", title, "", "| method | per seed | mean |", "|---|---|---|"]
                lines += [
                    f"| {method} | {_seed_text(diffs)} | {_mean_text(diffs)} |"
                    for _, method, diffs in paired
                ]
        lines += _omni_against_labelled_only_student(table)
    if table["ablations"]:
        lines += ["", f"Ablations at {spec.ablation_fraction * 100:g} % labels:", ""]
        lines += ["| variant | F1 | student F1 |", "|---|---|---|"]
        ablation_student = table.get("student", {}).get("ablations", {})
        lines += [
            f"| {k} | {_cell_text(v)} | {_cell_text(ablation_student.get(k, []))} |"
            for k, v in table["ablations"].items()
        ]
    return "\n".join(lines) + "\n"


def _omni_against_labelled_only_student(table: dict) -> list[str]:
    """Markdown lines: the omni methods paired with supervised_ema's student, for a grid
    without a labelled_only cell. That student is labelled_only's training itself (its EMA
    teacher never feeds back, ``test_supervised_ema_is_the_supervised_student_with_an_ema_
    teacher``), so this is the comparison with the labelled domain alone over the same steps.
    """
    if "labelled_only" in table["omni_by_seed"]:
        return []
    base = table["student"].get("omni_by_seed", {}).get("supervised_ema", {})
    rows = []
    for method, per_seed in sorted(table["omni_by_seed"].items()):
        if method == "supervised_ema":
            continue
        diffs = [(seed, f1 - base[seed]) for seed, f1 in sorted(per_seed.items()) if seed in base]
        if diffs:
            rows.append(f"| {method} | {_seed_text(diffs)} | {_mean_text(diffs)} |")
    if not rows:
        return []
    return [
        "",
        "Omni, difference to labelled-only training (supervised_ema's student weights: the "
        "same supervised steps on the labelled domain, no EMA):",
        "",
        "| method | per seed | mean |",
        "|---|---|---|",
        *rows,
    ]


def common_seed_medians(table: dict, spec: GridSpec) -> dict[str, tuple[int, dict[str, float]]]:
    """Per label fraction: (n, {method: median F1 over the n seeds that every method of the
    row has}), with each control that ran on those n seeds too. A median over other seeds
    than its neighbours' compares seeds, not methods: the pretrained checkpoints of two
    seeds differ by up to 12 points at 10 %."""
    out = {}
    for key, row in table.get("by_seed", {}).items():
        per_method = {m: row[table_key(m)] for m in spec.methods if row.get(table_key(m))}
        if not per_method:
            continue
        seeds = set.intersection(*(set(v) for v in per_method.values()))
        if seeds:
            per_method |= {c: row[c] for c in spec.controls if seeds <= set(row.get(c, {}))}
            medians = {m: statistics.median(v[s] for s in seeds) for m, v in per_method.items()}
            out[key] = (len(seeds), medians)
    return out


def plot_fractions(table: dict, spec: GridSpec, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = common_seed_medians(table, spec)
    fractions = sorted(rows, key=float)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method in _columns(spec):
        keys = [k for k in fractions if method in rows[k][1]]
        if keys:
            xs = [100 * float(k) for k in keys]
            style = "--" if method in spec.controls else "-"
            ys = [100 * rows[k][1][method] for k in keys]
            ax.plot(xs, ys, style, marker="o", label=method)
    for key in fractions:
        ax.annotate(
            f"n={rows[key][0]}",
            (100 * float(key), 0),
            xycoords=("data", "axes fraction"),
            xytext=(0, 3),
            textcoords="offset points",
            ha="center",
            fontsize=7,
        )
    # Log scale: the paper's fractions (5 to 100 %) spread evenly.
    ax.set_xscale("log")
    ax.set_xticks([100 * float(k) for k in fractions], [f"{100 * float(k):g}" for k in fractions])
    ax.minorticks_off()
    ax.set_xlabel("labelled scans (%)")
    ax.set_ylabel("F1 (%)")
    ax.set_title("median over the seeds each row's methods share (n)", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(out: Path, spec: GridSpec, results_dir: Path) -> dict:
    table = summarize(load_results(out), spec)
    results_dir.mkdir(parents=True, exist_ok=True)
    (results_dir / "semi.json").write_text(json.dumps(table, indent=2))
    (results_dir / "semi.md").write_text(markdown_tables(table, spec))
    if table["fractions"]:
        plot_fractions(table, spec, results_dir / "semi_f1_vs_fraction.png")
    return table


def selected_cells(spec: GridSpec, only: str | None) -> list[Cell]:
    """The grid's cells whose name contains ``only``, with the pretrain cells they need."""
    cells = grid_cells(spec)
    if not only:
        return cells
    wanted = {c for c in cells if only in c.name}
    wanted |= {c.pretrain for c in wanted if c.setting != "pretrain" and spec.pretrain_steps > 0}
    return [c for c in cells if c in wanted]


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
