"""The one train step shared by the local loop and every Ray worker.

Plain torch: no Ray, no torch.distributed. A DDP-wrapped student works because
forward/backward go through ``state.student`` and the EMA unwraps ``.module``.

Design choices (see the paper, Sec. III):
- The QMT consistency (Eq. 3) is applied to the final head only: the teacher's
  final head is its prediction, and the intermediate student heads are already
  deep-supervised on labelled scans; it covers every scan of the batch
  (labelled and unlabelled), as in Mean Teacher.
- L_GMF = d(P(y_T), y_TR) (Eq. 10): the student final-head quad nearest to the
  teacher quad y_T by centre (Eq. 2) is pulled to its refit y_TR. Both are kept in
  the scan's own frame and moved by this step's T, so in asynchronous mode a
  refit from an older teacher step maps the same way (at most
  ``semi.gmf_max_label_age`` steps older, when set); with ``semi.gmf_delivery_lag`` a
  refit enters the bank at a fixed step after its request, not when it happens to be back.
  Synchronous mode uses this step's refits only: an invalid one gives no pseudo-label.
- ``semi.support_weight`` > 0 adds a term beyond the paper (omnipq.semi.support): on the
  unlabelled scans, final-head proposals that the student's own view of the scan leaves
  unsupported are trained towards "no wall".
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from omnipq.config import JobConfig, SemiConfig, uses_gmf, uses_qmt
from omnipq.data.batch import Batch
from omnipq.geometry.transforms import (
    SceneTransform,
    apply_to_batch,
    apply_to_prediction,
    sample_transform,
)
from omnipq.losses.supervised import layout_loss
from omnipq.model.output import QuadPrediction
from omnipq.semi.ema import ema_momentum, update_teacher
from omnipq.semi.gmf import select_quad_to_refine
from omnipq.semi.qmt import (
    consistency_loss,
    match_teacher_to_student,
    quad_distance,
    sigmoid_rampup,
)
from omnipq.semi.refiner import (
    PseudoLabelBank,
    PseudoLabelRefiner,
    RefinedQuad,
    RefineRequest,
    ScheduledRefiner,
)
from omnipq.semi.support import quad_point_coverage, unsupported_score_loss
from omnipq.training.records import StepInputs, StepMetrics
from omnipq.training.state import TrainState

LOG = logging.getLogger(__name__)

# How long a synchronous step waits for its own refits before counting them as missed.
SYNC_REFIT_TIMEOUT_S = 300.0
SYNC_POLL_S = 0.5


def _quad_of(prediction: QuadPrediction, b: int, q: int) -> np.ndarray:
    """(8,) float32 ``[c, n, (w, h)]`` of quad ``q`` in scene ``b``."""
    return (
        torch.cat([prediction.center[b, q], prediction.normal[b, q], prediction.size[b, q]])
        .detach()
        .cpu()
        .numpy()
        .astype(np.float32)
    )


def request_refits(
    teacher_raw: QuadPrediction,
    teacher_view: Batch,
    teacher_step: int,
    min_score: float,
    rng: np.random.Generator,
    pick: str = "uniform",
) -> list[RefineRequest]:
    """One RefineRequest per unlabelled scene whose teacher has a quad above ``min_score``.

    The quad is in the scan's own frame (the untransformed teacher view), with the
    teacher view's points and normals, so the refit does not depend on this step's T.
    ``pick`` is the rule that chooses it (``semi.gmf_pick``, select_quad_to_refine).
    """
    if teacher_view.normals is None:
        raise ValueError(
            "GMF needs point normals in the teacher view, but the batch has none; "
            "estimate them when loading (omnipq.data.preprocess.ensure_normals) or "
            "convert the data with --normals"
        )
    quadness = teacher_raw.quadness.detach()  # (B, Q)
    # The quad choice draws from a torch generator seeded by this step's numpy rng.
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    requests = []
    for b in np.flatnonzero(~teacher_view.labelled.cpu().numpy()):
        q = select_quad_to_refine(quadness[b].cpu(), min_score, generator, pick)
        if q is None:
            continue
        requests.append(
            RefineRequest(
                scan_id=teacher_view.scan_ids[b],
                teacher_step=teacher_step,
                quad=_quad_of(teacher_raw, b, q),
                points=teacher_view.points[b].cpu().numpy(),
                normals=teacher_view.normals[b].cpu().numpy(),
            )
        )
    return requests


def collect_refits(
    refiner: PseudoLabelRefiner | ScheduledRefiner,
    requests: list[RefineRequest],
    step: int,
    semi: SemiConfig,
) -> tuple[list[RefinedQuad], int]:
    """Submit, and take the refits this step hands to the bank. Returns (those refits, how
    many requests will give no pseudo-label).

    Synchronous mode waits (up to SYNC_REFIT_TIMEOUT_S) for this step's own refits: the
    ones that did not come back are missed. Asynchronous mode with a schedule
    (``semi.gmf_delivery_lag`` > 0: a ``ScheduledRefiner``) takes the refits due at this
    step; its misses are the requests the full queue dropped and the due refits that never
    came back. Without a schedule it takes whatever is ready now, from this or earlier
    steps; its misses are the dropped requests (the pool counts the ones that time out
    later, ``GmfPoolStats.timed_out``).
    """
    taken = refiner.submit(requests) if requests else 0
    dropped = len(requests) - taken
    if semi.gmf_async and semi.gmf_delivery_lag > 0:
        results, lost = refiner.deliver(step)
        return results, dropped + lost
    if semi.gmf_async:
        return list(refiner.poll(0.0)), dropped
    waiting = {(r.scan_id, r.teacher_step) for r in requests}
    results: list[RefinedQuad] = []
    deadline = time.monotonic() + SYNC_REFIT_TIMEOUT_S
    while waiting and time.monotonic() < deadline:
        for result in refiner.poll(min(SYNC_POLL_S, max(0.0, deadline - time.monotonic()))):
            results.append(result)
            waiting.discard((result.scan_id, result.teacher_step))
    return results, len(waiting)


def oldest_usable_teacher_step(step: int, asynchronous: bool, max_age: int) -> int | None:
    """The oldest teacher step whose pseudo-label the student may use at ``step``.

    Synchronous mode: this step's own (an invalid refit means no pseudo-label, never an
    older one). Asynchronous mode: any older one, or at most ``max_age`` steps old when
    ``max_age`` > 0 (``semi.gmf_max_label_age``). None: no limit.
    """
    if not asynchronous:
        return step
    return step - max_age if max_age > 0 else None


def pseudo_label_loss(
    student: QuadPrediction,
    scan_ids: tuple[str, ...],
    transforms: list[SceneTransform],
    bank: PseudoLabelBank,
    scene_mask: list[bool],
    min_teacher_step: int | None = None,
) -> tuple[torch.Tensor, int]:
    """Eq. (10), d(P(y_T), y_TR), averaged over the masked scenes that have a label in the bank.

    P(y_T) is the student quad nearest (Eq. 2) to the teacher quad y_T that the label was
    refined from, as in the paper; matching to y_TR instead could pick another student quad
    whenever the refit moves the centre.

    Args:
        student: (B, Q) final-head predictions in this step's frame.
        scan_ids, transforms, scene_mask: B each; the mask selects the unlabelled scenes.
        min_teacher_step: labels from older teachers are ignored (synchronous mode passes
            this step, so an invalid refit means no pseudo-label rather than an old one).

    Returns:
        (scalar loss, number of scenes that contributed).
    """
    terms = []
    for b, scan_id in enumerate(scan_ids):
        label = bank.lookup(scan_id, min_teacher_step) if scene_mask[b] else None
        if label is None:
            continue
        # Both quads are stored in the scan's own frame; move them into this step's.
        pair = transforms[b].apply_quads(np.stack([label.teacher_quad, label.quad]))
        pair = torch.as_tensor(pair, dtype=student.center.dtype, device=student.center.device)
        teacher, refined = pair[0], pair[1]  # (8,) each
        index = match_teacher_to_student(teacher[None, None, 0:3], student.center[b : b + 1])[0, 0]
        terms.append(
            quad_distance(
                student.center[b, index],
                student.normal[b, index],
                student.size[b, index],
                refined[0:3],
                refined[3:6],
                refined[6:8],
            ).reshape(())
        )
    if not terms:
        return student.center.new_zeros(()), 0
    return torch.stack(terms).mean(), len(terms)


# Steps in a row without a finite gradient before a run stops: one odd batch is skipped, a
# run that keeps producing them has diverged (a learning rate too high, a broken input).
MAX_SKIPPED_STEPS_IN_A_ROW = 10


class DivergedError(ValueError):
    """A training whose gradients stayed NaN or inf for too many steps in a row."""


def _skip_update(state: TrainState, loss: float, scan_ids: list[str]) -> None:
    shown = ", ".join(scan_ids[:8]) + (", ..." if len(scan_ids) > 8 else "")
    if state.skipped_in_a_row >= MAX_SKIPPED_STEPS_IN_A_ROW:
        raise DivergedError(
            f"step {state.step}: the gradients were NaN or inf for {state.skipped_in_a_row} "
            f"steps in a row (loss {loss}; this step's scans: {shown}); the training has "
            "diverged: lower optim.lr / optim.decoder_lr or set optim.grad_clip"
        )
    LOG.warning(
        "step %d: NaN or inf gradient (loss %s), its update skipped (scans: %s)",
        state.step,
        loss,
        shown,
    )


def train_step(
    state: TrainState,
    inputs: StepInputs,
    config: JobConfig,
    refiner: PseudoLabelRefiner | ScheduledRefiner | None,
    bank: PseudoLabelBank | None,
    rng: np.random.Generator,
) -> StepMetrics:
    """One optimizer step: L = L_sup + lambda_QMT L_QMT + lambda_GMF L_GMF (Eq. 11), then EMA.

    Args:
        inputs: the student view (B scans, labelled first or mixed) and, for the semi
            methods, the teacher view of the same scans sampled with another seed.
        refiner, bank: the pseudo-label pool and the latest refit per scan (GMF only).
        rng: this step's generator (transforms, GMF quad choice).
    """
    semi = config.semi
    method = semi.method
    device = next(state.student_module.parameters()).device
    student_view = inputs.student_view.to(device)
    batch_size = student_view.size
    # One T per scene (Sec. III-A): flip / rotate / scale, applied before the student ...
    transforms = [sample_transform(rng, config.data.augment) for _ in range(batch_size)]
    student_batch = apply_to_batch(transforms, student_view)

    state.student.train()
    output = state.student(student_batch.points)
    supervised = layout_loss(
        output, student_batch.walls, student_batch.wall_mask, student_batch.labelled, config.loss
    )
    total = supervised.total

    qmt_value = qmt_weight = distance = gmf_value = support_value = 0.0
    requested = accepted = missed = unsupported = supported = 0
    # The teacher's predictions feed QMT and GMF; the support term reads the student alone.
    if uses_qmt(method) or uses_gmf(method):
        if state.teacher is None:
            raise ValueError(f"semi.method = {method!r} needs a teacher, the train state has none")
        if inputs.teacher_view is None:
            raise ValueError(f"semi.method = {method!r} needs StepInputs.teacher_view")
        teacher_view = inputs.teacher_view.to(device)
        state.teacher.eval()
        with torch.no_grad():
            teacher_raw = state.teacher(teacher_view.points).final
        # ... and after the teacher, on its predictions (equivariance).
        teacher_pred = apply_to_prediction(transforms, teacher_raw)

        if uses_qmt(method):
            qmt_weight = semi.qmt_weight * sigmoid_rampup(state.step, semi.qmt_rampup_steps)
            consistency = consistency_loss(
                output.final,
                teacher_pred,
                plain=semi.qmt_plain,
                sample_mask=torch.ones(batch_size, dtype=torch.bool, device=device),
            )
            total = total + qmt_weight * consistency.total
            qmt_value = float(consistency.total.detach())
            distance = float(consistency.mean_distance)

        if uses_gmf(method):
            if refiner is None or bank is None:
                raise ValueError(f"semi.method = {method!r} needs a pseudo-label refiner and bank")
            requests = request_refits(
                teacher_raw, teacher_view, state.step, semi.gmf_min_score, rng, semi.gmf_pick
            )
            results, missed = collect_refits(refiner, requests, state.step, semi)
            bank.update(results)
            requested = len(requests)
            accepted = sum(r.quad is not None for r in results)
            unlabelled = [not lab for lab in student_view.labelled.tolist()]
            gmf, _ = pseudo_label_loss(
                output.final,
                student_view.scan_ids,
                transforms,
                bank,
                unlabelled,
                min_teacher_step=oldest_usable_teacher_step(
                    state.step, semi.gmf_async, semi.gmf_max_label_age
                ),
            )
            total = total + semi.gmf_weight * gmf
            gmf_value = float(gmf.detach())

    if semi.support_weight > 0:
        if student_batch.normals is None:
            raise ValueError("semi.support_weight > 0 needs point normals in the batch")
        unlabelled_scenes = ~student_batch.labelled  # (B,)
        # Labelled scenes have their score targets already; only the others are measured.
        coverage = torch.ones_like(output.final.quadness.detach())  # (B, Q)
        coverage[unlabelled_scenes] = quad_point_coverage(
            student_batch.points[unlabelled_scenes],
            student_batch.normals[unlabelled_scenes],
            output.final.as_quads()[unlabelled_scenes],
        )  # in this step's frame, like the points
        support = unsupported_score_loss(
            output.final.score_logits,
            coverage,
            unlabelled_scenes,
            semi.support_min_coverage,
            semi.support_keep_coverage,
            semi.support_keep_balanced,
        )
        total = total + semi.support_weight * support.total
        support_value = float(support.total.detach())
        unsupported = support.num_unsupported
        supported = support.num_supported

    state.optimizer.zero_grad(set_to_none=True)
    total.backward()
    params = [p for p in state.student.parameters() if p.grad is not None]
    max_norm = config.optim.grad_clip if config.optim.grad_clip > 0 else float("inf")
    grad_norm = float(torch.nn.utils.clip_grad_norm_(params, max_norm)) if params else 0.0
    lr = float(state.optimizer.param_groups[0]["lr"])
    # A NaN or inf gradient would make every weight NaN from here on (and the next
    # checkpoint with them). The step is taken without its update instead: the schedule
    # and the data position go on, so the run's path stays a function of the step. DDP has
    # averaged the gradients before this, so every rank skips the same steps.
    update_skipped = not math.isfinite(grad_norm)
    if update_skipped:
        state.skipped_in_a_row += 1
        _skip_update(state, float(total.detach()), student_view.scan_ids)
    else:
        state.skipped_in_a_row = 0
        state.optimizer.step()
    state.scheduler.step()

    momentum = 0.0
    if state.teacher is not None and not update_skipped:
        momentum = ema_momentum(state.step, semi.ema_max_momentum)
        update_teacher(state.teacher, state.student_module, momentum)
    step = state.step
    state.step += 1
    num_labelled = int(student_view.labelled.sum())
    return StepMetrics(
        step=step,
        loss=float(total.detach()),
        supervised=float(supervised.total.detach()),
        score=float(supervised.score.detach()),
        center=float(supervised.center.detach()),
        normal=float(supervised.normal.detach()),
        size=float(supervised.size.detach()),
        corner=float(supervised.corner.detach()),
        qmt=qmt_value,
        qmt_weight=float(qmt_weight),
        gmf=gmf_value,
        support=support_value,
        support_unsupported=unsupported,
        support_supported=supported,
        teacher_student_distance=distance,
        pseudo_labels_requested=requested,
        pseudo_labels_accepted=accepted,
        pseudo_labels_missed=missed,
        ema_momentum=momentum,
        lr=lr,
        grad_norm=grad_norm,
        update_skipped=update_skipped,
        num_labelled=num_labelled,
        num_unlabelled=batch_size - num_labelled,
    )
