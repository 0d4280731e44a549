"""One typed config tree, loaded from the TOML files in ``jobs/``.

Every section is a plain frozen dataclass; each builder takes only its own
section. Unknown keys and wrongly typed values are errors that name the key.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A job file that does not match the config tree."""


@dataclass(frozen=True)
class SetAbstractionConfig:
    """One PointNet++ set-abstraction level."""

    num_centers: int
    radius: float
    num_neighbors: int
    mlp: tuple[int, ...]  # output widths; the input width is implied by the level below


@dataclass(frozen=True)
class ModelConfig:
    """The PQ-Transformer layout branch. ``preset`` picks the defaults (``small`` or ``paper``);
    any other key given in the job file overrides the preset."""

    preset: str = "small"
    num_points: int = 4096
    set_abstraction: tuple[SetAbstractionConfig, ...] = ()
    fp_channels: int = 128  # channels of the seed features after feature propagation
    num_proposals: int = 64
    d_model: int = 128
    num_layers: int = 3
    num_heads: int = 4
    ffn_dim: int = 256
    dropout: float = 0.1


def model_preset(name: str) -> dict:
    """The keys of a named model preset (see ``omnipq model-info`` for parameter counts)."""
    match name:
        case "paper":
            # The reference sizes (reference notes: PQ-Transformer layout branch).
            return dict(
                num_points=40000,
                set_abstraction=(
                    SetAbstractionConfig(2048, 0.2, 64, (128, 128, 256)),
                    SetAbstractionConfig(1024, 0.4, 32, (256, 256, 512)),
                    SetAbstractionConfig(512, 0.8, 16, (256, 256, 512)),
                    SetAbstractionConfig(256, 1.2, 16, (256, 256, 512)),
                ),
                fp_channels=288,
                num_proposals=256,
                d_model=288,
                num_layers=6,
                num_heads=8,
                ffn_dim=2048,
                dropout=0.1,
            )
        case "small":
            # Sized to train at a few scans per second on a 2-core CPU. 4096 points are ~10x
            # sparser than the paper's 40k, so the radii grow ~sqrt(10)/1.5 (a 0.2 m ball would
            # hold ~4 points) and the centre counts shrink; 256 seeds still give 8 per wall.
            return dict(
                num_points=4096,
                set_abstraction=(
                    SetAbstractionConfig(512, 0.4, 16, (32, 32, 64)),
                    SetAbstractionConfig(256, 0.8, 16, (64, 64, 128)),
                    SetAbstractionConfig(128, 1.2, 16, (128, 128, 128)),
                    SetAbstractionConfig(64, 1.6, 16, (128, 128, 128)),
                ),
                fp_channels=128,
                num_proposals=64,
                d_model=128,
                num_layers=3,
                num_heads=4,
                ffn_dim=256,
                dropout=0.1,
            )
        case "tiny":
            # A debug size that trains a step in well under a second (tests, smoke runs).
            return dict(
                num_points=512,
                set_abstraction=(
                    SetAbstractionConfig(128, 0.4, 8, (16, 16, 32)),
                    SetAbstractionConfig(64, 0.8, 8, (32, 32, 32)),
                    SetAbstractionConfig(32, 1.2, 8, (32, 32, 32)),
                    SetAbstractionConfig(16, 1.6, 8, (32, 32, 32)),
                ),
                fp_channels=32,
                num_proposals=16,
                d_model=32,
                num_layers=1,
                num_heads=2,
                ffn_dim=64,
                dropout=0.1,
            )
        case _:
            raise ConfigError(
                f"model.preset: unknown preset {name!r} (known: 'small', 'paper', 'tiny')"
            )


@dataclass(frozen=True)
class AugmentConfig:
    """The paper's Sec. III-A / IV-A data transformation."""

    flip: bool = True  # flip along x and along y, p = 0.5 each
    rotate: bool = True  # random multiple of 90 deg plus U[-max_jitter_deg, max_jitter_deg]
    max_jitter_deg: float = 5.0
    scale: bool = True
    scale_min: float = 0.85
    scale_max: float = 1.15


@dataclass(frozen=True)
class DataConfig:
    """Where the scans come from. Paths are local folders or ``s3://bucket/prefix``."""

    train: str = "data/synth-scannet/train"
    val: str = "data/synth-scannet/val"
    # empty: the rest of ``train`` (semi; all of it when every scan is labelled) or nothing
    # (supervised)
    unlabelled: str = ""
    labelled_fraction: float = 1.0  # first int(N * p) scans of the sorted train ids
    max_val_scans: int = 0  # 0 = all
    # FPS over a 50k-point scan costs ~0.5 s here: a seeded random subsample to this many
    # points, once at load time, makes the per-view FPS ~4x cheaper (0 = off).
    presample_points: int = 0
    # 0: fresh FPS views every epoch (the paper). V > 0: V FPS samples per scan, computed once
    # (and stored under ``view_cache`` when set, shared by every run on the same data), cycled
    # so that the student and the teacher still see two different samples.
    num_view_variants: int = 0
    view_cache: str = ""
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + per-iteration cosine schedule (reference learning rates)."""

    lr: float = 2e-3
    decoder_lr: float = 1e-4
    weight_decay: float = 5e-4
    grad_clip: float = 0.1
    warmup_steps: int = 0
    min_lr_ratio: float = 0.01


@dataclass(frozen=True)
class LossConfig:
    """The reference supervised layout loss."""

    # center: the reference rule (seed within positive_radius of a GT wall centre);
    # center_xy: the same in the horizontal plane; surface: seed within positive_radius of a
    # GT wall rectangle (see losses.supervised).
    assignment: str = "center"
    positive_radius: float = 0.3
    negative_radius: float = 0.6
    score_class_weights: tuple[float, float] = (0.4, 0.6)
    score_weight: float = 0.5
    # assignment: the reference (positive seeds are walls); quality: a positive's score target
    # is the quality of its own predicted quad, 1 - worst corner error / (2 quality_tolerance),
    # so a score above 0.5 means "all corners within quality_tolerance" (the metric's test);
    # matched: one-to-one, per GT wall only its closest positive quad is a score positive and
    # its other positives are score negatives (losses.supervised.one_to_one_positives).
    score_target: str = "assignment"
    quality_tolerance: float = 0.4
    # Weight of the mean corner distance (L1 in metres, either corner order), 0 in the
    # reference: it ties centre, normal and size together the way the metric does.
    corner_weight: float = 0.0


SEMI_METHODS = ("supervised", "supervised_ema", "qmt", "gmf", "qmt_gmf", "support")


def has_teacher(method: str) -> bool:
    """Whether the run keeps an EMA teacher (and is scored with it)."""
    return method != "supervised"


def uses_unlabelled(method: str) -> bool:
    """Whether the run reads unlabelled scans and feeds the teacher its own view of them.
    ``supervised_ema`` keeps a teacher but never shows it (or the student) an unlabelled scan:
    the control that separates the EMA averaging from what the unlabelled scans teach.
    ``support`` reads them for the score term of ``semi.support_weight`` alone."""
    return method in ("qmt", "gmf", "qmt_gmf", "support")


def uses_qmt(method: str) -> bool:
    return method in ("qmt", "qmt_gmf")


def uses_gmf(method: str) -> bool:
    return method in ("gmf", "qmt_gmf")


# semi.gmf_pick's values (semi.gmf.select_quad_to_refine).
QUAD_PICK_RULES = ("uniform", "weighted", "best")


@dataclass(frozen=True)
class SemiConfig:
    """Quad Mean Teacher (Sec. III-A) and Gamma Mixture Filtering (Sec. III-B)."""

    # supervised | qmt | gmf | qmt_gmf, or supervised_ema: the supervised loss alone with an
    # EMA teacher that is scored (the control for what the teacher's averaging alone gives),
    # or support: supervised_ema plus the unlabelled scans' support score term alone (an
    # extension beyond the paper; needs support_weight > 0).
    method: str = "supervised"
    ema_max_momentum: float = 0.999  # momentum = min(1 - 1/(step+1), this)
    qmt_weight: float = 0.05
    qmt_rampup_steps: int = 1000  # SESS sigmoid ramp-up exp(-5 (1 - t)^2)
    qmt_plain: bool = False  # all confidences 1: the Mean Teacher ablation (Table 4)
    gmf_weight: float = 5e-4
    gmf_filter: str = "mixture"  # mixture | fixed (the epsilon_D ablation, Table 5)
    gmf_epsilon: float = 0.2
    gmf_min_score: float = 0.1
    # Which teacher quad of a scene is refitted: uniform | weighted | best
    # (semi.gmf.select_quad_to_refine; the paper does not say, uniform is the released rule).
    gmf_pick: str = "uniform"
    # The points nearest the quad (hybrid metric) that the mixture is fitted to. The released
    # code fits 10,000 points of its 40,000-point views (how it picks them is not recorded);
    # fitting the nearest ones is omnipq's choice (semi.gmf._nearest_candidates says why), so
    # this count is a setting the paper does not have. Keep it well below model.num_points:
    # the small-preset grids up to omni_1000_eq10 fitted the whole view (4096 of 4096), the
    # later ones (from the *_cand1024 grids on) a quarter of it (1024).
    gmf_num_candidates: int = 10000
    gmf_min_points: int = 300
    gmf_num_size_samples: int = 16  # K_s
    # How a quad is re-estimated from its kept points: quantile (Sec. III-B: mean, quantile
    # sizes) or extent (their robust extent, semi.gmf.extent_quads_from_points).
    gmf_size_rule: str = "quantile"
    # Refit steps per pseudo-label, each on the quad grown by gmf_reach metres past its edges
    # (semi.gmf.refine_walls_iteratively; the test-time refit uses 5 and 0.5). 1 and 0: the
    # paper's single refit, which can only shrink a quad, never grow it to its wall's end.
    gmf_refit_steps: int = 1
    gmf_reach: float = 0.0
    gmf_async: bool = False  # True: refits come from the pool, keyed by scan and teacher step
    # Asynchronous mode: a pseudo-label refined from a teacher more than this many steps
    # older than the student is not used (0: no limit). A scan's label usually comes from its
    # previous visit, one epoch of the unlabelled pool earlier (pool / unlabelled_per_batch
    # steps), so a limit below that turns GMF off.
    gmf_max_label_age: int = 0
    # Asynchronous mode: > 0 hands each refit over (into the bank) exactly this many steps
    # after the step that asked for it, waiting for a late one (omnipq.semi.refiner.
    # ScheduledRefiner), so a run repeats bit for bit; the refits of the last gmf_delivery_lag
    # steps overlap with training. 0: each refit is used from whichever step it is back by,
    # never waiting, and the run depends on timing.
    gmf_delivery_lag: int = 2
    unlabelled_per_batch: int = 0  # 0: same as the labelled batch size
    # An extension beyond the paper (omnipq.semi.support), off at 0: on unlabelled scans, the
    # student's final-head proposals whose face is covered by in-plane points in less than
    # support_min_coverage of its 0.4 m cells are trained towards "no wall" with this weight.
    support_weight: float = 0.0
    support_min_coverage: float = 0.5
    # > 0: proposals the student keeps (wall probability > 0.5) covered in at least this share
    # of their cells are held at "wall" (in the same mean as the unsupported ones unless
    # support_keep_balanced), so that the push on those does not lower the walls it finds
    # (0: off).
    support_keep_coverage: float = 0.0
    # True: the held proposals get their own mean, added to the unsupported ones' mean, so
    # that a few held among a thousand pushed still weigh as much (needs the keep anchor).
    support_keep_balanced: bool = False


@dataclass(frozen=True)
class EvalConfig:
    """The layout F1 protocol."""

    nms_iou: float = 0.25
    score_threshold: float = 0.5
    corner_tolerance: float = 0.4
    wall_thickness: float = 0.1
    # Refit every kept prediction to the scan's own points this many times before scoring
    # (0: the model's quads as they are). The refit is the GMF filter with the extent rule
    # (training.predict.refine_predictions); the protocol's NMS then runs again.
    refine_steps: int = 0
    # Beyond the protocol (0: off): drop every kept prediction whose face has points lying in
    # its plane in fewer than this share of its 0.4 m cells, in the view the model saw
    # (training.predict.drop_unsupported, omnipq.semi.support.quad_point_coverage).
    min_coverage: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """The loop."""

    num_steps: int = 1000
    batch_size: int = 4
    eval_every: int = 250
    checkpoint_every: int = 250
    log_every: int = 10
    seed: int = 0
    num_threads: int = 0  # 0: torch default
    device: str = "auto"  # auto | cpu | cuda
    # Start from the student weights of this checkpoint (teacher = the same weights), with a
    # fresh optimizer and schedule: the released Omni-PQ recipe starts semi-supervised
    # training from a supervised checkpoint. Empty: random initialisation.
    init_checkpoint: str = ""
    # Local mode: serve Prometheus metrics on 127.0.0.1:<port> while training (0: off).
    metrics_port: int = 0


@dataclass(frozen=True)
class RayConfig:
    """The distributed service (only read by ``omnipq.distributed``)."""

    address: str = ""  # empty: start or join a local cluster
    num_workers: int = 2
    use_gpu: bool = False
    cpus_per_worker: float = 0.5
    cpus_per_data_task: float = 0.5
    # Scan files per Ray Data block (one read + preprocess task each): fewer task launches
    # and split-coordinator hops per scan; 1 gives the finest order at the block level.
    scans_per_block: int = 4
    # Most read + preprocess tasks of one dataset running at once (0: as many as its CPU
    # share allows). Each task may need a worker process of its own, which imports torch and
    # open3d first; a small node that starts more of them than it has cores waits for all.
    max_data_tasks: int = 0
    num_gmf_actors: int = 1
    cpus_per_gmf_actor: float = 0.25
    gmf_queue_size: int = 8
    gmf_timeout_s: float = 30.0
    max_failures: int = 2
    num_checkpoints_to_keep: int = 2
    storage_path: str = ""  # empty: <run.out_dir>/ray
    object_store_memory_mb: int = 0  # 0: Ray's default


@dataclass(frozen=True)
class RunConfig:
    name: str = "run"
    out_dir: str = "runs"


@dataclass(frozen=True)
class JobConfig:
    """The whole job file."""

    run: RunConfig = field(default_factory=RunConfig)
    model: ModelConfig = field(default_factory=lambda: ModelConfig(**model_preset("small")))
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    semi: SemiConfig = field(default_factory=SemiConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    ray: RayConfig = field(default_factory=RayConfig)

    @property
    def run_dir(self) -> Path:
        return Path(self.run.out_dir) / self.run.name


def _coerce(value, annotation, where: str):
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(annotation, value, where)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{where}: union types are not supported in the config tree")
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {annotation}")


def _build(cls, values: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(
            f"{where or 'top level'}: unknown key(s) {unknown}; known: {sorted(names)}"
        )
    missing = sorted(
        f.name
        for f in dataclasses.fields(cls)
        if f.name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    )
    if missing:
        raise ConfigError(f"{where or 'top level'}: missing key(s) {missing}")
    values = dict(values)
    if cls is ModelConfig:
        values = {**model_preset(values.get("preset", "small")), **values}
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = _coerce(value, hints[name], f"{where}.{name}" if where else name)
    return cls(**kwargs)


def config_from_dict(values: dict) -> JobConfig:
    """Build and validate a :class:`JobConfig` from nested plain values."""
    config = _build(JobConfig, values, "")
    validate_config(config)
    return config


def _read_job_file(path: Path) -> dict:
    """The plain values of a job TOML file; a ConfigError names the file when it is missing
    or not TOML."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such job file") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None


def load_config(path: str | Path, overrides: dict | None = None) -> JobConfig:
    """Read a job TOML file; ``overrides`` (nested dict) win over the file."""
    path = Path(path)
    values = _read_job_file(path)
    if overrides:
        values = merge_dicts(values, overrides)
    try:
        return config_from_dict(values)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from None


SYNTH_KEYS = ("train", "val", "unlabelled")


@dataclass(frozen=True)
class SynthSpec:
    """Synthetic rooms to generate into one data folder when it does not exist: a job
    file's ``[synthesize.<train|val|unlabelled>]`` table, e.g.
    ``[synthesize.train] domain = "scannet", num_scans = 24, seed = 0``."""

    domain: str
    num_scans: int
    seed: int = 0


def load_job(path: str | Path, overrides: list[str]) -> tuple[JobConfig, dict[str, SynthSpec]]:
    """The validated config and the ``[synthesize]`` specs of a job file; ``overrides`` are
    ``--set SECTION.KEY=VALUE`` texts. Both entry points (the local ``omnipq train`` and the
    Ray ``python -m omnipq.job``) read job files with it, so one file runs under either."""
    path = Path(path)
    values = _read_job_file(path)
    values = merge_dicts(values, parse_overrides(overrides))
    synth_table = values.pop("synthesize", {})
    unknown = sorted(set(synth_table) - set(SYNTH_KEYS))
    if unknown:
        raise ConfigError(
            f"{path}: synthesize: unknown key(s) {unknown}; known: {list(SYNTH_KEYS)}"
        )
    try:
        specs = {
            key: _coerce(spec, SynthSpec, f"synthesize.{key}") for key, spec in synth_table.items()
        }
        return config_from_dict(values), specs
    except ConfigError as error:
        # The bad value may come from the command line rather than the file: name both.
        where = f"{path} with --set {' '.join(overrides)}" if overrides else str(path)
        raise ConfigError(f"{where}: {error}") from None


def parse_overrides(items: list[str]) -> dict:
    """``["train.num_steps=50", "run.name=x"]`` -> nested dict; values are TOML literals
    (a value that is not valid TOML is taken as a plain string)."""
    overrides: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node = overrides
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {part} is set twice")
        node[parts[-1]] = value
    return overrides


def merge_dicts(base: dict, override: dict) -> dict:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_dicts(merged[key], value)
        else:
            merged[key] = value
    return merged


def config_to_dict(config) -> dict:
    """Plain nested values (tuples as lists), e.g. to store beside a result."""
    return _plain(dataclasses.asdict(config))


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _positive(v) -> bool:
    return v > 0


def _non_negative(v) -> bool:
    return v >= 0


def _unit(v) -> bool:
    return 0 <= v <= 1


# The range of every numeric setting a type alone does not bound, as (dotted key, test,
# what it must be). A value outside it would fail late, deep in the model or the data code,
# with a message that does not name the key (a batch of 0 scans, 0 heads, a momentum of 2).
RANGES: tuple[tuple[str, Callable[[float], bool], str], ...] = (
    *((f"model.{k}", _positive, "> 0") for k in ("num_points", "fp_channels", "num_proposals")),
    *((f"model.{k}", _positive, "> 0") for k in ("d_model", "num_heads", "ffn_dim")),
    ("model.num_layers", _non_negative, ">= 0"),
    ("model.dropout", lambda v: 0 <= v < 1, "in [0, 1)"),
    ("data.max_val_scans", _non_negative, ">= 0 (0: all)"),
    ("data.presample_points", _non_negative, ">= 0 (0: off)"),
    ("data.num_view_variants", _non_negative, ">= 0 (0: fresh views)"),
    ("data.augment.max_jitter_deg", _non_negative, ">= 0"),
    ("data.augment.scale_min", _positive, "> 0"),
    ("data.augment.scale_max", _positive, "> 0"),
    ("loss.positive_radius", _positive, "> 0"),
    ("loss.negative_radius", _positive, "> 0"),
    ("loss.score_weight", _non_negative, ">= 0"),
    ("loss.quality_tolerance", _positive, "> 0"),
    ("loss.corner_weight", _non_negative, ">= 0"),
    ("optim.lr", _non_negative, ">= 0"),
    ("optim.decoder_lr", _non_negative, ">= 0"),
    ("optim.weight_decay", _non_negative, ">= 0"),
    ("optim.grad_clip", _non_negative, ">= 0 (0: off)"),
    ("optim.warmup_steps", _non_negative, ">= 0"),
    ("optim.min_lr_ratio", _unit, "in [0, 1]"),
    ("semi.ema_max_momentum", lambda v: 0 <= v < 1, "in [0, 1)"),
    ("semi.qmt_weight", _non_negative, ">= 0"),
    ("semi.qmt_rampup_steps", _non_negative, ">= 0"),
    ("semi.gmf_weight", _non_negative, ">= 0"),
    ("semi.gmf_epsilon", _positive, "> 0"),
    ("semi.gmf_min_score", _unit, "in [0, 1]"),
    ("semi.gmf_num_candidates", _positive, "> 0"),
    ("semi.gmf_min_points", _positive, "> 0"),
    ("semi.gmf_num_size_samples", _positive, "> 0"),
    ("semi.unlabelled_per_batch", _non_negative, ">= 0 (0: the labelled batch size)"),
    ("semi.gmf_refit_steps", _positive, ">= 1"),
    ("semi.gmf_reach", _non_negative, ">= 0"),
    ("semi.support_weight", _non_negative, ">= 0 (0: off)"),
    ("semi.support_min_coverage", _unit, "in [0, 1]"),
    ("semi.support_keep_coverage", _unit, "0 (off) or in [support_min_coverage, 1]"),
    ("eval.nms_iou", _unit, "in [0, 1]"),
    ("eval.score_threshold", _unit, "in [0, 1]"),
    ("eval.corner_tolerance", _positive, "> 0"),
    ("eval.wall_thickness", _positive, "> 0"),
    ("eval.refine_steps", _non_negative, ">= 0"),
    ("eval.min_coverage", _unit, "in [0, 1] (0: off)"),
    ("train.num_steps", _non_negative, ">= 0"),
    ("train.batch_size", _positive, "> 0"),
    *((f"train.{k}", _non_negative, ">= 0 (0: off)") for k in ("eval_every", "checkpoint_every")),
    ("train.log_every", _non_negative, ">= 0 (0: off)"),
    ("train.num_threads", _non_negative, ">= 0 (0: torch's default)"),
    ("train.metrics_port", lambda v: 0 <= v <= 65535, "a port in [0, 65535] (0: off)"),
    ("ray.num_workers", _positive, "> 0"),
    *((f"ray.{k}", _positive, "> 0") for k in ("cpus_per_worker", "cpus_per_data_task")),
    ("ray.num_gmf_actors", _positive, "> 0"),
    ("ray.cpus_per_gmf_actor", _positive, "> 0"),
    ("ray.gmf_queue_size", _positive, "> 0"),
    ("ray.gmf_timeout_s", _positive, "> 0"),
    ("ray.max_failures", lambda v: v >= -1, ">= -1 (-1: no limit)"),
    ("ray.num_checkpoints_to_keep", _positive, "> 0"),
    ("ray.object_store_memory_mb", _non_negative, ">= 0 (0: Ray's default)"),
)


def check_ranges(section, prefix: str = "") -> None:
    """Check ``section`` (the job, or one of its tables named ``prefix``, e.g. ``"eval"``)
    against :data:`RANGES`; raises ConfigError naming the first key out of its range."""
    head = f"{prefix}." if prefix else ""
    for key, within, requirement in RANGES:
        if not key.startswith(head):
            continue
        value = section
        for part in key[len(head) :].split("."):
            value = getattr(value, part)
        # NaN fails every comparison, so `not within` alone would let it through some tests.
        if not math.isfinite(value) or not within(value):
            raise ConfigError(f"{key}: must be {requirement}, got {value}")


def _check_ranges(config: JobConfig) -> None:
    check_ranges(config)
    weights = config.loss.score_class_weights
    if not all(math.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
        raise ConfigError(f"loss.score_class_weights: must be >= 0, not both 0, got {weights}")
    augment = config.data.augment
    if augment.scale_min > augment.scale_max:
        raise ConfigError(
            f"data.augment.scale_min ({augment.scale_min}) is above scale_max ({augment.scale_max})"
        )
    points = config.model.num_points
    for level, sa in enumerate(config.model.set_abstraction):
        key = f"model.set_abstraction[{level}]"
        if sa.num_centers <= 0 or sa.num_neighbors <= 0 or not 0 < sa.radius < math.inf:
            raise ConfigError(f"{key}: num_centers, num_neighbors and radius must be > 0")
        if not sa.mlp or min(sa.mlp) <= 0:
            raise ConfigError(f"{key}: mlp must list at least one width, each > 0")
        if sa.num_centers > points:
            # Each level samples its centres from the level below (the view at level 0).
            raise ConfigError(
                f"{key}: {sa.num_centers} centres from the {points} points below it "
                "(model.num_points or the level before)"
            )
        points = sa.num_centers


def validate_config(config: JobConfig) -> None:
    """Cross-field checks that a type alone cannot express."""
    _check_ranges(config)
    if config.train.seed < 0:
        # Every derived stream (views, rank offsets, refit draws) goes through SeedSequence.
        raise ConfigError(f"train.seed: {config.train.seed} is negative; use a seed >= 0")
    if config.semi.method not in SEMI_METHODS:
        raise ConfigError(f"semi.method: {config.semi.method!r} is not one of {SEMI_METHODS}")
    if config.loss.assignment not in ("center", "center_xy", "surface"):
        raise ConfigError(
            f"loss.assignment: {config.loss.assignment!r} is not center, center_xy or surface"
        )
    if config.loss.score_target not in ("assignment", "quality", "matched"):
        raise ConfigError(
            f"loss.score_target: {config.loss.score_target!r} is not assignment, quality or matched"
        )
    if config.loss.negative_radius < config.loss.positive_radius:
        raise ConfigError("loss.negative_radius must be at least loss.positive_radius")
    if config.semi.gmf_size_rule not in ("quantile", "extent"):
        raise ConfigError(
            f"semi.gmf_size_rule: {config.semi.gmf_size_rule!r} is not 'quantile' or 'extent'"
        )
    if config.semi.gmf_pick not in QUAD_PICK_RULES:
        raise ConfigError(
            f"semi.gmf_pick: {config.semi.gmf_pick!r} is not one of {', '.join(QUAD_PICK_RULES)}"
        )
    if config.semi.gmf_max_label_age < 0:
        raise ConfigError("semi.gmf_max_label_age must be >= 0 (0: no limit)")
    if config.semi.gmf_delivery_lag < 0:
        raise ConfigError("semi.gmf_delivery_lag must be >= 0 (0: as each refit is back)")
    if config.semi.method == "support" and config.semi.support_weight <= 0:
        raise ConfigError("semi.method = 'support' needs semi.support_weight > 0")
    keep = config.semi.support_keep_coverage
    if keep != 0 and not config.semi.support_min_coverage <= keep <= 1:
        raise ConfigError(
            "semi.support_keep_coverage must be 0 (off) or in [support_min_coverage, 1], "
            f"got {keep}"
        )
    if config.semi.support_keep_balanced and keep == 0:
        raise ConfigError("semi.support_keep_balanced needs semi.support_keep_coverage > 0")
    if config.semi.gmf_filter not in ("mixture", "fixed"):
        raise ConfigError(
            f"semi.gmf_filter: {config.semi.gmf_filter!r} is not 'mixture' or 'fixed'"
        )
    if (
        uses_gmf(config.semi.method)
        and config.semi.gmf_filter == "mixture"
        and config.semi.gmf_num_candidates >= config.model.num_points
    ):
        # Not an error (the finished grids ran so), but the whole view's metric values are
        # multi-modal (far walls, floor, clutter), and the two-gamma fit can split the
        # wrong populations: benchmarks/results/gmf_filter_precision.md.
        log.warning(
            "semi.gmf_num_candidates = %d is not below model.num_points = %d: GMF's mixture "
            "is fitted to the whole view, not to the points near the quad; the released code "
            "fits 10,000 of a 40,000-point view (a quarter: %d here)",
            config.semi.gmf_num_candidates,
            config.model.num_points,
            config.model.num_points // 4,
        )
    if not 0.0 < config.data.labelled_fraction <= 1.0:
        raise ConfigError("data.labelled_fraction: must be in (0, 1]")
    if config.train.device not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"train.device: {config.train.device!r} is not auto, cpu or cuda")
    if config.data.num_view_variants == 1 and config.semi.method != "supervised":
        raise ConfigError(
            "data.num_view_variants: a teacher needs at least 2 cached views per scan "
            "(student and teacher see different samples)"
        )
    if not config.model.set_abstraction:
        raise ConfigError("model.set_abstraction: at least one level is needed")
    if config.ray.scans_per_block < 1:
        raise ConfigError("ray.scans_per_block: must be at least 1")
    if config.ray.max_data_tasks < 0:
        raise ConfigError("ray.max_data_tasks: must be 0 (no cap) or more")
    if config.model.d_model % config.model.num_heads:
        raise ConfigError("model.d_model must be divisible by model.num_heads")
