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
    """

    target: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor
    distance: torch.Tensor


class SupervisedLoss(NamedTuple):
    """The loss and its terms, each a scalar tensor averaged over the heads."""

    total: torch.Tensor
    score: torch.Tensor
    center: torch.Tensor
    normal: torch.Tensor
    size: torch.Tensor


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
    return Assignment(target=target, positive=positive, negative=negative, distance=nearest)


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
) -> torch.Tensor:
    """Weighted 2-class cross-entropy over positives and negatives.  (B, Q, 2) -> scalar.

    Per-proposal CE times its class weight, divided by the number of positives + negatives
    (the reference; torch's weighted 'mean' would divide by the sum of weights instead).
    """
    labels = positive.long()
    weights = score_logits.new_tensor(class_weights)
    ce = F.cross_entropy(score_logits.transpose(1, 2), labels, weight=weights, reduction="none")
    return _masked_mean(ce, positive | negative)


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
    """The quad loss of one head: centre + normal + size + score_weight * score."""
    target = assignment.target
    score = score_loss(
        head.score_logits, assignment.positive, assignment.negative, config.score_class_weights
    )
    center = center_loss(head.center, target[..., 0:3], assignment.positive)
    normal = normal_loss(head.normal, target[..., 3:6], assignment.positive)
    size = size_loss(head.size, target[..., 6:8], assignment.positive)
    total = center + normal + size + config.score_weight * score
    return SupervisedLoss(total=total, score=score, center=center, normal=normal, size=size)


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
