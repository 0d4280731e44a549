"""Typed records passed between the train step, the loops and the monitoring sinks."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from omnipq.data.batch import Batch


@dataclass(frozen=True)
class StepInputs:
    """What one training step consumes.

    Fields:
        student_view: (B scans) the batch the student sees, before the step's transform T;
            labelled and unlabelled scans together, ``student_view.labelled`` tells which.
        teacher_view: the same scans in the same order, sampled with another FPS seed
            (the paper's invariant transformation); None for supervised-only training.
    """

    student_view: Batch
    teacher_view: Batch | None = None


@dataclass(frozen=True)
class StepMetrics:
    """Scalars of one step (plain floats, already detached)."""

    step: int
    loss: float
    supervised: float
    score: float
    center: float
    normal: float
    size: float
    corner: float = 0.0  # mean corner distance of the positives (m), logged even at weight 0
    qmt: float = 0.0
    qmt_weight: float = 0.0
    gmf: float = 0.0
    support: float = 0.0  # the unsupported-quad score term (semi.support_weight), unweighted
    support_unsupported: int = 0  # proposals it pushed towards "no wall"
    support_supported: int = 0  # kept proposals it held at "wall" (semi.support_keep_coverage)
    teacher_student_distance: float = 0.0  # mean matched quad distance, Eq. (1)
    pseudo_labels_requested: int = 0
    pseudo_labels_accepted: int = 0
    pseudo_labels_missed: int = 0  # refits not ready in time (asynchronous pool)
    ema_momentum: float = 0.0
    lr: float = 0.0
    grad_norm: float = 0.0
    update_skipped: bool = False  # the gradients were not finite: no weight changed
    num_labelled: int = 0
    num_unlabelled: int = 0

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class EvalResult:
    """The layout metric over a dataset (counts pooled over scenes)."""

    precision: float
    recall: float
    f1: float
    strict_precision: float
    strict_recall: float
    strict_f1: float
    num_pred: int
    num_gt: int
    tp: int
    strict_tp: int
    num_scans: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        out.update(self.extra)
        return out
