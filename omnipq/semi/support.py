"""Point support of predicted quads, and a score term on the unsupported ones.

**An extension beyond the paper** (off by default, ``semi.support_weight = 0``). The paper's
two unlabelled terms act on the geometry of matched quads: QMT (Eq. 3) pulls the student
quad nearest each teacher quad, GMF (Eq. 10) one student quad per scene to its refit.
Neither has a term on the quadness of a quad that matches no wall, and on a new domain
those false positives are what holds F1 down: on the arkit-like rooms every omni model
keeps about 50 quads per room for 7.45 walls, 62 % of them on no wall's plane
(benchmarks/results/score_support.md). An unlabelled scan still says where its walls are
not: a quad whose face holds almost no points lying in its plane cannot be a wall. This
term makes the student score such quads as non-walls.

Pure tensor math, no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

# A supporting point lies within this distance of the quad's plane (m) ...
SUPPORT_PLANE_DISTANCE = 0.1
# ... with its normal within this angle of the quad's (either sign: estimated normals have
# no reliable one) ...
SUPPORT_NORMAL_ANGLE_DEG = 30.0
# ... and the quad's face is cut into square cells of this side (m), the protocol's corner
# tolerance: coverage is the share of cells holding a supporting point. A share of cells,
# not a point density, so that a sensor's point density does not enter.
SUPPORT_CELL = 0.4
# Faces larger than this many cells along the wall / up are counted on this grid (the
# rest of the face is clipped into the last cell): 12.8 m x 6.4 m, above any room's wall.
_MAX_CELLS_U = 32
_MAX_CELLS_V = 16


class QuadSupport(NamedTuple):
    """The points behind each quad.

    Fields:
        supports: (B, Q, N) bool, point n lies in quad q's plane and inside its face, with
            its normal aligned with the quad's.
        coverage: (B, Q) the share of the quad's face cells that hold a supporting point.
    """

    supports: torch.Tensor
    coverage: torch.Tensor


def quad_point_support(
    points: torch.Tensor,
    normals: torch.Tensor,
    quads: torch.Tensor,
    plane_distance: float = SUPPORT_PLANE_DISTANCE,
    normal_angle_deg: float = SUPPORT_NORMAL_ANGLE_DEG,
    cell: float = SUPPORT_CELL,
) -> QuadSupport:
    """Which points support each quad, and the share of its face cells they cover.

    Args:
        points: (B, N, 3) scan points (padding by repetition is harmless).
        normals: (B, N, 3) unit point normals, any sign.
        quads: (B, Q, >=8) ``[c, n, w, h, ...]``, vertical quads (the face spans the
            horizontal axis ``n x z`` and ``z``).
    Returns:
        :class:`QuadSupport`, no gradient; coverage in [0, 1].
    """
    with torch.no_grad():
        quads = quads[..., :8].to(points.dtype)
        center = quads[..., 0:3]  # (B, Q, 3)
        normal = F.normalize(quads[..., 3:6], dim=-1, eps=1e-12)
        width = quads[..., 6].clamp(min=1e-6)  # (B, Q)
        height = quads[..., 7].clamp(min=1e-6)
        axis = torch.stack(
            [normal[..., 1], -normal[..., 0], torch.zeros_like(normal[..., 0])], dim=-1
        )
        axis = F.normalize(axis, dim=-1, eps=1e-12)  # (B, Q, 3)

        def coordinate(direction: torch.Tensor) -> torch.Tensor:
            """(B, Q, 3) -> (B, Q, N): (p - c) . direction, as one matmul per scene."""
            along = direction @ points.transpose(1, 2)
            return along - (center * direction).sum(-1, keepdim=True)

        across = coordinate(normal).abs()
        u = coordinate(axis) + width[..., None] / 2  # along the wall, from its edge
        v = points[:, None, :, 2] - center[..., 2:3] + height[..., None] / 2  # up, from its bottom
        cos = (normal @ normals.transpose(1, 2)).abs()
        supports = (
            (across < plane_distance)
            & (cos > math.cos(math.radians(normal_angle_deg)))
            & (u >= 0)
            & (u <= width[..., None])
            & (v >= 0)
            & (v <= height[..., None])
        )  # (B, Q, N)
        num_u = torch.ceil(width / cell).clamp(1, _MAX_CELLS_U).long()  # (B, Q)
        num_v = torch.ceil(height / cell).clamp(1, _MAX_CELLS_V).long()
        iu = torch.minimum((u / cell).long().clamp(min=0), num_u[..., None] - 1)
        iv = torch.minimum((v / cell).long().clamp(min=0), num_v[..., None] - 1)
        num_cells = _MAX_CELLS_U * _MAX_CELLS_V
        # Points that support nothing go to one spare column, dropped after the scatter.
        index = torch.where(supports, iu * _MAX_CELLS_V + iv, torch.full_like(iu, num_cells))
        occupied = torch.zeros((*index.shape[:2], num_cells + 1), dtype=torch.bool)
        occupied = occupied.to(points.device).scatter_(-1, index, True)[..., :num_cells]
        coverage = occupied.sum(-1).to(points.dtype) / (num_u * num_v).to(points.dtype)
        return QuadSupport(supports=supports, coverage=coverage)


def quad_point_coverage(
    points: torch.Tensor, normals: torch.Tensor, quads: torch.Tensor
) -> torch.Tensor:
    """(B, N, 3) points, (B, N, 3) normals, (B, Q, >=8) quads -> (B, Q) the share of each
    quad's face cells holding a point in its plane (:func:`quad_point_support`)."""
    return quad_point_support(points, normals, quads).coverage


class SupportScoreLoss(NamedTuple):
    """The support score term.

    Fields:
        total: scalar, the mean cross-entropy over the proposals it acts on (towards "no
            wall" for the unsupported ones, "wall" for the kept supported ones) of the
            selected scenes, or the sum of the two groups' means when balanced; a zero
            tied to the graph when there are none.
        num_unsupported: how many proposals were pushed towards "no wall".
        num_supported: how many were held at "wall" (0 unless ``keep_coverage`` is set).
    """

    total: torch.Tensor
    num_unsupported: int
    num_supported: int = 0


def unsupported_score_loss(
    score_logits: torch.Tensor,
    coverage: torch.Tensor,
    scene_mask: torch.Tensor,
    min_coverage: float,
    keep_coverage: float = 0.0,
    balanced: bool = False,
) -> SupportScoreLoss:
    """Cross-entropy towards "no wall" for every proposal whose coverage is below
    ``min_coverage``, in the masked scenes.

    Supported quads are not pushed up by default, since a quad on a wall's plane with the
    wrong extent is supported too. With ``keep_coverage`` > 0, a proposal the student already
    keeps (wall probability above 0.5) whose coverage is at least ``keep_coverage`` is held
    at "wall": without that anchor the push on the unsupported ones also lowers the scores
    of the walls the student finds (a score head cannot compute the coverage exactly), and
    half of them or more fall under the protocol's threshold (results/claims.md).

    ``balanced`` gives the held proposals their own mean, added to the negatives' mean: in
    one pooled mean they are a few in a thousand on a new domain (under 1 % of the term on
    the arkit-like rooms), too few to hold anything.

    Args:
        score_logits: (B, Q, 2) the student's (no wall, wall) logits.
        coverage: (B, Q) from :func:`quad_point_coverage`.
        scene_mask: (B,) bool, the scenes that take part (the unlabelled ones).
    """
    log_p = F.log_softmax(score_logits, dim=-1)  # (B, Q, 2)
    unsupported = (coverage < min_coverage) & scene_mask[:, None]  # (B, Q)
    if keep_coverage > 0:
        kept = log_p[..., 1].detach() > math.log(0.5)
        supported = (coverage >= keep_coverage) & kept & scene_mask[:, None]
    else:
        supported = torch.zeros_like(unsupported)
    # Multiplying by the masks (not indexing) keeps the graph shape fixed for DDP.
    push = -(log_p[..., 0] * unsupported).sum()
    hold = -(log_p[..., 1] * supported).sum()
    if balanced:
        total = push / unsupported.sum().clamp(min=1) + hold / supported.sum().clamp(min=1)
    else:
        total = (push + hold) / (unsupported.sum() + supported.sum()).clamp(min=1)
    return SupportScoreLoss(
        total=total, num_unsupported=int(unsupported.sum()), num_supported=int(supported.sum())
    )
