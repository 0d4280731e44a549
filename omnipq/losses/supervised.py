"""The reference supervised layout loss (PQ-Transformer), split into named terms.

Pure math on tensors: no I/O, no devices. Glossary: B batch, Q quad proposals,
G ground-truth walls (zero-padded, ``wall_mask`` marks the real ones).

Normalisation follows the reference: every term is a sum over the scans of the batch
divided by the number of contributing proposals of the whole batch (+1e-6), so an
all-unlabelled batch gives exact zeros that still carry a graph to the output.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from omnipq.config import LossConfig
from omnipq.geometry.quads import MIRRORED_CORNER_ORDER
from omnipq.model.output import LayoutOutput, QuadPrediction

_EPS = 1e-6
# Smooth-L1 transition point (torch's default, the reference's nn.SmoothL1Loss()).
SMOOTH_L1_BETA = 1.0


class Assignment(NamedTuple):
    """Targets for each proposal.

    Fields:
        target: (B, Q, 8) the nearest GT wall ``[c, n, w, h]`` (meaningless where not positive).
        positive: (B, Q) bool, nearest GT centre closer than ``positive_radius``.
        negative: (B, Q) bool, farther than ``negative_radius`` (or no GT wall at all).
        distance: (B, Q) distance to the nearest GT centre (inf without GT walls).
        wall_index: (B, Q) long, index of that nearest GT wall (0 without GT walls).
    """

    target: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor
    distance: torch.Tensor
    wall_index: torch.Tensor


class SupervisedLoss(NamedTuple):
    """The loss and its terms, each a scalar tensor averaged over the heads."""

    total: torch.Tensor
    score: torch.Tensor
    center: torch.Tensor
    normal: torch.Tensor
    size: torch.Tensor
    corner: torch.Tensor


def assign_targets(
    proposal_xyz: torch.Tensor,
    walls: torch.Tensor,
    wall_mask: torch.Tensor,
    labelled: torch.Tensor,
    config: LossConfig,
) -> Assignment:
    """Assign each proposal seed to its nearest GT wall, no Hungarian matching.

    ``config.assignment``: ``center`` (the reference) measures the distance to the GT wall
    centre; ``surface`` to the GT wall rectangle, so every seed lying on a wall is a
    positive for it (many more positives per wall: it learns in far fewer steps).

    (B, Q, 3), (B, G, 8), (B, G) bool, (B,) bool -> Assignment. Unlabelled scans get
    neither positives nor negatives; in between the two radii is ignored.
    """
    with torch.no_grad():
        if config.assignment == "surface":
            distance = seed_to_wall_distance(proposal_xyz.float(), walls.float())
        elif config.assignment == "center_xy":
            distance = torch.cdist(proposal_xyz[..., :2].float(), walls[..., :2].float())
        else:
            distance = torch.cdist(proposal_xyz.float(), walls[..., :3].float())  # (B, Q, G)
        distance = distance.masked_fill(~wall_mask[:, None, :], float("inf"))
        nearest, index = distance.min(dim=-1)  # (B, Q)
        use = labelled.bool()[:, None]
        positive = (nearest < config.positive_radius) & use
        negative = (nearest > config.negative_radius) & use
    target = torch.gather(walls, 1, index.unsqueeze(-1).expand(-1, -1, walls.shape[-1]))
    return Assignment(
        target=target, positive=positive, negative=negative, distance=nearest, wall_index=index
    )


def seed_to_wall_distance(points: torch.Tensor, walls: torch.Tensor) -> torch.Tensor:
    """Euclidean distance from points to wall rectangles.  (B, Q, 3), (B, G, 8) -> (B, Q, G).

    The rectangle has centre c, unit normal n, tangent t = (n_y, -n_x, 0) and half sizes
    (w/2, h/2): d^2 = ((p - c).n)^2 + relu(|(p - c).t| - w/2)^2 + relu(|(p - c)_z| - h/2)^2.
    """
    offset = points[:, :, None, :] - walls[:, None, :, 0:3]  # (B, Q, G, 3)
    normal = walls[:, None, :, 3:6]
    tangent = torch.stack([normal[..., 1], -normal[..., 0], torch.zeros_like(normal[..., 0])], -1)
    across = (offset * normal).sum(-1)
    along = (offset * tangent).sum(-1).abs() - walls[:, None, :, 6] / 2
    up = offset[..., 2].abs() - walls[:, None, :, 7] / 2
    return torch.sqrt(across**2 + along.clamp(min=0) ** 2 + up.clamp(min=0) ** 2)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, Q), (B, Q) bool -> scalar: sum over the mask / (count + eps)."""
    return (values * mask).sum() / (mask.sum() + _EPS)


def score_loss(
    score_logits: torch.Tensor,
    positive: torch.Tensor,
    negative: torch.Tensor,
    class_weights: tuple[float, float],
    target: torch.Tensor | None = None,
) -> torch.Tensor:
    """Weighted 2-class cross-entropy over positives and negatives.  (B, Q, 2) -> scalar.

    Per-proposal CE times its class weight, divided by the number of positives + negatives
    (the reference; torch's weighted 'mean' would divide by the sum of weights instead).
    ``target``: optional (B, Q) soft wall probability for the positives (see
    :func:`quad_quality`); the CE is then against (1 - q, q) and the class weight is the
    same mixture of the two weights. Negatives always have target 0.
    """
    if target is None:
        labels = positive.long()
        weights = score_logits.new_tensor(class_weights)
        ce = F.cross_entropy(score_logits.transpose(1, 2), labels, weight=weights, reduction="none")
        return _masked_mean(ce, positive | negative)
    q = torch.where(positive, target.detach(), torch.zeros_like(target))
    log_p = F.log_softmax(score_logits, dim=-1)  # (B, Q, 2)
    ce = -((1.0 - q) * log_p[..., 0] + q * log_p[..., 1])
    weight = (1.0 - q) * class_weights[0] + q * class_weights[1]
    return _masked_mean(ce * weight, positive | negative)


def quad_corners_torch(
    center: torch.Tensor, normal: torch.Tensor, size: torch.Tensor
) -> torch.Tensor:
    """(..., 3), (..., 3), (..., 2) -> (..., 4, 3) corners in the order of geometry.quads.

    The normal is used as given (the head's is unit and horizontal).
    """
    tangent = torch.stack([normal[..., 1], -normal[..., 0], torch.zeros_like(normal[..., 0])], -1)
    up = torch.zeros_like(center)
    up[..., 2] = 1.0
    along = (size[..., 0:1] / 2) * tangent  # (..., 3)
    vertical = (size[..., 1:2] / 2) * up
    offsets = torch.stack(
        [-along - vertical, along - vertical, along + vertical, -along + vertical], dim=-2
    )
    return center[..., None, :] + offsets


def corner_errors(head: QuadPrediction, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-quad corner distances to the target quad in the better corner order.

    (B, Q) quads, (B, Q, 8) targets -> (mean distance (B, Q), worst distance (B, Q)); the
    order (direct or mirrored) is the one with the smaller worst distance, as in the metric.
    """
    pred = quad_corners_torch(head.center, head.normal, head.size)
    gt = quad_corners_torch(target[..., 0:3], target[..., 3:6], target[..., 6:8])
    direct = (pred - gt).norm(dim=-1)  # (B, Q, 4)
    mirrored = (pred - gt[..., list(MIRRORED_CORNER_ORDER), :]).norm(dim=-1)
    use_direct = direct.detach().amax(-1) <= mirrored.detach().amax(-1)
    chosen = torch.where(use_direct[..., None], direct, mirrored)
    return chosen.mean(-1), chosen.amax(-1)


def one_to_one_positives(
    worst_corner: torch.Tensor, positive: torch.Tensor, wall_index: torch.Tensor, num_walls: int
) -> torch.Tensor:
    """Per GT wall, the one positive proposal whose quad is closest to it (worst corner).

    (B, Q) errors, (B, Q) bool, (B, Q) long, G -> (B, Q) bool with at most one True per
    (scan, wall); on an exact tie the lowest proposal index wins. This is the score target
    of ``score_target = "matched"``: the standard metric rewards every accurate duplicate
    but NMS cannot remove duplicates that differ along the wall, so the score should single
    out one proposal per wall and push its duplicates down.
    """
    batch, queries = worst_corner.shape
    cost = worst_corner.detach().masked_fill(~positive, float("inf"))
    best = cost.new_full((batch, num_walls), float("inf"))
    best = best.scatter_reduce(1, wall_index, cost, reduce="amin")
    candidate = positive & (cost == best.gather(1, wall_index))
    # Ties: the first candidate per wall, by the smallest proposal index.
    order = torch.arange(queries, device=cost.device).expand(batch, -1)
    order = torch.where(candidate, order, torch.full_like(order, queries))
    first = torch.full((batch, num_walls), queries, device=cost.device, dtype=order.dtype)
    first = first.scatter_reduce(1, wall_index, order, reduce="amin")
    return candidate & (order == first.gather(1, wall_index))


def quad_quality(worst_corner: torch.Tensor, tolerance: float) -> torch.Tensor:
    """(B, Q) worst corner error -> (B, Q) quality in [0, 1], 0.5 exactly at ``tolerance``."""
    return (1.0 - worst_corner.detach() / (2.0 * tolerance)).clamp(0.0, 1.0)


def center_loss(
    center: torch.Tensor, target_center: torch.Tensor, positive: torch.Tensor
) -> torch.Tensor:
    """Smooth-L1 summed over xyz, mean over positives.  (B, Q, 3), (B, Q, 3) -> scalar."""
    per_quad = F.smooth_l1_loss(center, target_center, reduction="none", beta=SMOOTH_L1_BETA).sum(
        -1
    )
    return _masked_mean(per_quad, positive)


def normal_loss(
    normal: torch.Tensor, target_normal: torch.Tensor, positive: torch.Tensor
) -> torch.Tensor:
    """1 - cos (signed: a flipped normal costs 2), mean over positives.  (B, Q, 3) x2 -> scalar.

    Both are unit vectors (the head normalises, the GT is stored unit), so cos is the dot.
    """
    return _masked_mean(1.0 - (normal * target_normal).sum(-1), positive)


def size_loss(
    size: torch.Tensor, target_size: torch.Tensor, positive: torch.Tensor
) -> torch.Tensor:
    """Smooth-L1 on (w, h) summed, mean over positives.  (B, Q, 2), (B, Q, 2) -> scalar."""
    per_quad = F.smooth_l1_loss(size, target_size, reduction="none", beta=SMOOTH_L1_BETA).sum(-1)
    return _masked_mean(per_quad, positive)


def head_loss(head: QuadPrediction, assignment: Assignment, config: LossConfig) -> SupervisedLoss:
    """The quad loss of one head: centre + normal + size + score_weight * score
    (+ corner_weight * corner, and a quality score target, when configured)."""
    target = assignment.target
    mean_corner, worst_corner = corner_errors(head, target)
    quality = None
    score_positive, score_negative = assignment.positive, assignment.negative
    if config.score_target == "quality":
        quality = quad_quality(worst_corner, config.quality_tolerance)
    elif config.score_target == "matched":
        # The other positives of a wall become score negatives; geometry still uses them all.
        num_walls = int(assignment.wall_index.max()) + 1 if assignment.wall_index.numel() else 1
        score_positive = one_to_one_positives(
            worst_corner, assignment.positive, assignment.wall_index, num_walls
        )
        score_negative = assignment.negative | (assignment.positive & ~score_positive)
    score = score_loss(
        head.score_logits, score_positive, score_negative, config.score_class_weights, quality
    )
    center = center_loss(head.center, target[..., 0:3], assignment.positive)
    normal = normal_loss(head.normal, target[..., 3:6], assignment.positive)
    size = size_loss(head.size, target[..., 6:8], assignment.positive)
    corner = _masked_mean(mean_corner, assignment.positive)
    total = center + normal + size + config.score_weight * score + config.corner_weight * corner
    return SupervisedLoss(
        total=total, score=score, center=center, normal=normal, size=size, corner=corner
    )


def layout_loss(
    output: LayoutOutput,
    walls: torch.Tensor,
    wall_mask: torch.Tensor,
    labelled: torch.Tensor,
    config: LossConfig,
) -> SupervisedLoss:
    """The reference supervised loss averaged over all L + 1 heads.

    Args:
        output: the model output; targets are assigned once, by ``output.proposal_xyz``.
        walls: (B, G, 8) GT walls, zero-padded. wall_mask: (B, G) bool. labelled: (B,) bool.
    """
    assignment = assign_targets(output.proposal_xyz, walls, wall_mask, labelled, config)
    per_head = [head_loss(head, assignment, config) for head in output.heads]
    return SupervisedLoss(*(torch.stack(terms).mean() for terms in zip(*per_head, strict=True)))
