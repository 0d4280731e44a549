"""What a grid runs: its spec (a TOML file in ``benchmarks/grids/``), its cells and their
order, the ablations' overrides, the benchmark data, and when a finished cell still holds.

Pure bookkeeping: no training here (``runner``), no tables (``summary``).
"""

from __future__ import annotations

import json
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from omnipq.config import (
    has_teacher,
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


# The files of a cell's folder besides its checkpoint: the student's score of a teacher
# method (``runner.evaluate_student``) and a finished pretraining's weights, kept (and
# committed) beside its result: its continuations start from them. Its checkpoint.pt (3x
# the size, with the optimizer state) is not kept.
STUDENT_EVAL = "student_eval.json"
PRETRAIN_WEIGHTS = "weights.pt"


def cell_model_file(folder: Path) -> Path:
    """The model a finished cell's folder holds: its checkpoint (with the teacher, where it
    had one), else the weights a finished pretraining keeps instead of its checkpoint."""
    from omnipq.training.local import CHECKPOINT_NAME

    checkpoint = folder / CHECKPOINT_NAME
    return checkpoint if checkpoint.exists() else folder / PRETRAIN_WEIGHTS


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

    GMF's settings do not touch a run without GMF, nor QMT's a run without QMT, nor the
    teacher's momentum a run without a teacher, so a grid that changes only those reuses
    such finished cells (its pretrainings, its EMA controls) instead of refusing them as
    run with another config.
    """
    if key.startswith("semi.gmf_"):
        return uses_gmf(method)
    if key.startswith("semi.qmt_"):
        return uses_qmt(method)
    if key == "semi.unlabelled_per_batch" or key.startswith("semi.support_"):
        return uses_unlabelled(method)
    if key == "semi.ema_max_momentum":
        return has_teacher(method)
    return True


def selected_cells(spec: GridSpec, only: str | None) -> list[Cell]:
    """The grid's cells whose name contains ``only``, with the pretrain cells they need."""
    cells = grid_cells(spec)
    if not only:
        return cells
    wanted = {c for c in cells if only in c.name}
    wanted |= {c.pretrain for c in wanted if c.setting != "pretrain" and spec.pretrain_steps > 0}
    return [c for c in cells if c in wanted]
