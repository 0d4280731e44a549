"""The typed model output consumed by the losses, the teacher, GMF and the metric."""

from __future__ import annotations

from typing import NamedTuple

import torch


class QuadPrediction(NamedTuple):
    """One prediction head's quads.

    Fields:
        score_logits: (B, Q, 2) logits of (not a wall, wall).
        center: (B, Q, 3) metres.
        normal: (B, Q, 3) unit, horizontal (n_z = 0), normalised per quad.
        size: (B, Q, 2) (w, h) metres, positive.
    """

    score_logits: torch.Tensor
    center: torch.Tensor
    normal: torch.Tensor
    size: torch.Tensor

    @property
    def quadness(self) -> torch.Tensor:
        """(B, Q) probability that the quad is a wall."""
        return torch.softmax(self.score_logits, dim=-1)[..., 1]

    def as_quads(self) -> torch.Tensor:
        """(B, Q, 9) ``[cx, cy, cz, nx, ny, nz, w, h, score]``, the predictions-file layout."""
        return torch.cat([self.center, self.normal, self.size, self.quadness[..., None]], dim=-1)

    def detach(self) -> QuadPrediction:
        return QuadPrediction(*(t.detach() for t in self))


class LayoutOutput(NamedTuple):
    """Everything one forward pass produces.

    Fields:
        heads: the proposal-stage head first, then one head per decoder layer (L + 1 in all);
            every head is supervised, ``heads[-1]`` is the prediction.
        seed_xyz: (B, S, 3) positions of the seed points whose features the decoder attends to.
        proposal_xyz: (B, Q, 3) positions of the proposal seeds (FPS over the seeds); the
            supervised loss assigns targets by these positions.
    """

    heads: tuple[QuadPrediction, ...]
    seed_xyz: torch.Tensor
    proposal_xyz: torch.Tensor

    @property
    def final(self) -> QuadPrediction:
        return self.heads[-1]
