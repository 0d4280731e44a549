"""The paper's scene transformation (Sec. III-A, IV-A): flips, a z rotation and a scale.

One :class:`SceneTransform` acts on points, normals and quads, on numpy arrays and on
torch tensors alike (any leading dims, any device). The composition order is fixed::

    p' = s * R_z(angle) @ F @ p,      F = diag(fx, fy, 1),  fx = -1 if flip_x else 1, ...

so a flip happens first (in the scan's own frame), then the rotation about the z axis,
then the isotropic scale. Normals get the orthogonal part ``R_z(angle) @ F`` only (their
unit length and horizontality are preserved); quad sizes get the scale.

A transform with exactly one flip reverses orientation: the tangent ``t = (n_y, -n_x, 0)``
of the transformed normal is then minus the transformed tangent, so the transformed quad's
corners are the transformed corners in :data:`omnipq.geometry.quads.MIRRORED_CORNER_ORDER`.
The normal itself still points into the room.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch

from omnipq.config import AugmentConfig
from omnipq.data.batch import Batch
from omnipq.model.output import QuadPrediction

Array = TypeVar("Array", np.ndarray, torch.Tensor)


@dataclass(frozen=True)
class SceneTransform:
    """``p' = scale * R_z(angle) @ diag(fx, fy, 1) @ p`` (see the module doc).

    Fields:
        flip_x: mirror x -> -x (applied first).
        flip_y: mirror y -> -y (applied first).
        angle: rotation about +z in radians (applied after the flips).
        scale: isotropic scale factor, > 0 (applied last).
    """

    flip_x: bool = False
    flip_y: bool = False
    angle: float = 0.0
    scale: float = 1.0

    def __post_init__(self):
        if not self.scale > 0:
            raise ValueError(f"SceneTransform: scale must be > 0, got {self.scale}")

    @property
    def reverses_orientation(self) -> bool:
        """True when det(F) = -1 (exactly one flip): quad corner order gets mirrored."""
        return self.flip_x != self.flip_y

    def orthogonal_matrix(self) -> np.ndarray:
        """(3, 3) float64 ``R_z(angle) @ F``, the part that acts on normals."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        flips = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0])
        return rotation @ flips

    def linear_matrix(self) -> np.ndarray:
        """(3, 3) float64 ``scale * R_z(angle) @ F``, the map on points."""
        return self.scale * self.orthogonal_matrix()

    def inverse(self) -> SceneTransform:
        """The transform undoing this one, in the same composition order.

        ``(s R(a) F)^-1 = F R(-a) / s`` and ``F R(-a) = R(b) F`` with ``b = a`` when F is a
        reflection (one flip, F R F^-1 = R^-1) and ``b = -a`` otherwise (F = I or F = R(pi)).
        """
        angle = self.angle if self.reverses_orientation else -self.angle
        return SceneTransform(self.flip_x, self.flip_y, angle, 1.0 / self.scale)

    def apply_points(self, points: Array) -> Array:
        """(..., 3) -> (..., 3) points (numpy or torch, dtype and device kept)."""
        return _apply_matrix(self.linear_matrix(), points)

    def apply_normals(self, normals: Array) -> Array:
        """(..., 3) -> (..., 3) normals; orthogonal part only, so unit vectors stay unit."""
        return _apply_matrix(self.orthogonal_matrix(), normals)

    def apply_quads(self, quads: Array) -> Array:
        """(..., 8) ``[cx, cy, cz, nx, ny, nz, w, h]`` -> (..., 8): centre like a point,
        normal like a normal, (w, h) times the scale."""
        center = self.apply_points(quads[..., 0:3])
        normal = self.apply_normals(quads[..., 3:6])
        size = quads[..., 6:8] * self.scale
        if isinstance(quads, torch.Tensor):
            return torch.cat([center, normal, size], dim=-1)
        return np.concatenate([center, normal, size], axis=-1).astype(quads.dtype, copy=False)


IDENTITY = SceneTransform()


def _apply_matrix(matrix: np.ndarray, vectors: Array) -> Array:
    """(3, 3) float64 matrix, (..., 3) vectors -> (..., 3) ``matrix @ v`` per row."""
    if isinstance(vectors, torch.Tensor):
        m = torch.as_tensor(matrix, dtype=vectors.dtype, device=vectors.device)
        return vectors @ m.T
    # float64 product, then back to the input dtype (float32 scans stay float32).
    return (np.asarray(vectors, np.float64) @ matrix.T).astype(vectors.dtype, copy=False)


def sample_transform(rng: np.random.Generator, config: AugmentConfig) -> SceneTransform:
    """Draw one transform as in Sec. IV-A.

    Rotation: a random multiple of 90 deg plus U[-max_jitter_deg, max_jitter_deg]; flips
    along x and y with p = 0.5 each; scale U[scale_min, scale_max]. Every random number is
    drawn whatever the switches say, so turning one part off does not change the others.
    """
    flip_x, flip_y = rng.random(2) < 0.5
    quarter_turns = int(rng.integers(4))
    jitter = math.radians(float(rng.uniform(-config.max_jitter_deg, config.max_jitter_deg)))
    scale = float(rng.uniform(config.scale_min, config.scale_max))
    return SceneTransform(
        flip_x=bool(flip_x) and config.flip,
        flip_y=bool(flip_y) and config.flip,
        angle=(quarter_turns * math.pi / 2 + jitter) if config.rotate else 0.0,
        scale=scale if config.scale else 1.0,
    )


def _stacked_matrices(
    transforms: list[SceneTransform], like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """B transforms -> (B, 3, 3) linear, (B, 3, 3) orthogonal, (B,) scales on ``like``'s device."""
    as_t = lambda a: torch.as_tensor(np.stack(a), dtype=like.dtype, device=like.device)  # noqa: E731
    linear = as_t([t.linear_matrix() for t in transforms])
    orthogonal = as_t([t.orthogonal_matrix() for t in transforms])
    scales = torch.tensor([t.scale for t in transforms], dtype=like.dtype, device=like.device)
    return linear, orthogonal, scales


def _check_batch_size(transforms: list[SceneTransform], batch_size: int) -> None:
    if len(transforms) != batch_size:
        raise ValueError(f"got {len(transforms)} transforms for a batch of {batch_size}")


def apply_to_prediction(transforms: list[SceneTransform], pred: QuadPrediction) -> QuadPrediction:
    """Transform each batch element's quads by its own transform (scores unchanged).

    Args:
        transforms: B transforms.
        pred: centre (B, Q, 3), normal (B, Q, 3), size (B, Q, 2).
    """
    _check_batch_size(transforms, pred.center.shape[0])
    linear, orthogonal, scales = _stacked_matrices(transforms, pred.center)
    return QuadPrediction(
        score_logits=pred.score_logits,
        center=torch.einsum("bij,bqj->bqi", linear, pred.center),  # (B, Q, 3)
        normal=torch.einsum("bij,bqj->bqi", orthogonal, pred.normal),  # (B, Q, 3)
        size=pred.size * scales[:, None, None],  # (B, Q, 2)
    )


def apply_to_batch(transforms: list[SceneTransform], batch: Batch) -> Batch:
    """Transform points, normals and the real walls (``wall_mask``) of each scan; padding
    rows stay zero."""
    _check_batch_size(transforms, batch.size)
    linear, orthogonal, scales = _stacked_matrices(transforms, batch.points)
    points = torch.einsum("bij,bnj->bni", linear, batch.points)  # (B, N, 3)
    normals = None
    if batch.normals is not None:
        normals = torch.einsum("bij,bnj->bni", orthogonal, batch.normals)  # (B, N, 3)
    walls = batch.walls
    moved = torch.cat(
        [
            torch.einsum("bij,bgj->bgi", linear, walls[..., 0:3]),
            torch.einsum("bij,bgj->bgi", orthogonal, walls[..., 3:6]),
            walls[..., 6:8] * scales[:, None, None],
        ],
        dim=-1,
    )  # (B, G, 8)
    walls = torch.where(batch.wall_mask[..., None], moved, walls)
    return replace(batch, points=points, normals=normals, walls=walls)
