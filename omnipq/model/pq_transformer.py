"""The PQ-Transformer layout branch: PointNet++ backbone, quad proposals, transformer decoder.

Architecture only: no losses, no devices, no distribution (see the reference notes,
"PQ-Transformer, layout branch"). Glossary: B batch, N points, S seeds, Q quad
proposals, C channels, L decoder layers.
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from omnipq.config import ModelConfig, model_preset
from omnipq.model.output import LayoutOutput, QuadPrediction
from omnipq.model.pointnet2 import (
    FeaturePropagation,
    SetAbstraction,
    ball_query,
    farthest_point_sample,
    gather_points,
)

# Floor on the predicted (w, h): softplus can underflow to exactly 0 in float32.
_MIN_SIZE = 1e-4
# Raw horizontal normals shorter than this fall back to +x instead of dividing by ~0.
_NORMAL_EPS = 1e-6


class SamplingPlan(NamedTuple):
    """The coordinate-only part of a forward pass (FPS and ball-query indices).

    It depends on the input xyz and not on any weight, so a data pipeline can compute it
    per scan ahead of time (``plan_sampling``) and the train step then only gathers.

    Fields:
        center_idx: per SA level, (B, S_l) indices into the level below's points.
        group_idx: per SA level, (B, S_l, k_l) neighbour indices into the level below.
        proposal_idx: (B, Q) indices into the seeds (the points of SA level 2).
    """

    center_idx: tuple[torch.Tensor, ...]
    group_idx: tuple[torch.Tensor, ...]
    proposal_idx: torch.Tensor


@torch.no_grad()
def plan_sampling(
    points: torch.Tensor, config: ModelConfig, start: torch.Tensor | None = None
) -> SamplingPlan:
    """All FPS and ball-query indices of one forward pass.  (B, N, 3) -> SamplingPlan.

    Needs no weights, so a data worker can run it per scan (B = 1) and ``stack_plans``
    the results. ``start`` (B,) long is the first FPS index at the input level (default 0).
    """
    center_idx, group_idx = [], []
    xyz = points
    for i, level in enumerate(config.set_abstraction):
        centers = farthest_point_sample(xyz, level.num_centers, start if i == 0 else None)
        center_xyz = gather_points(xyz, centers)
        center_idx.append(centers)
        group_idx.append(ball_query(xyz, center_xyz, level.radius, level.num_neighbors))
        xyz = center_xyz
        if i == 1:
            seed_xyz = xyz
    proposal_idx = farthest_point_sample(seed_xyz, config.num_proposals)
    return SamplingPlan(tuple(center_idx), tuple(group_idx), proposal_idx)


def stack_plans(plans: list[SamplingPlan]) -> SamplingPlan:
    """Per-scan plans (B = 1 each, or any B) -> one plan for their concatenated batch."""
    return SamplingPlan(
        center_idx=tuple(
            torch.cat(level) for level in zip(*(p.center_idx for p in plans), strict=True)
        ),
        group_idx=tuple(
            torch.cat(level) for level in zip(*(p.group_idx for p in plans), strict=True)
        ),
        proposal_idx=torch.cat([p.proposal_idx for p in plans]),
    )


class QuadHead(nn.Module):
    """Features -> one ``QuadPrediction``: 2 score logits, centre offset, normal, size."""

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(d_model, d_model),
            nn.LayerNorm(d_model),
            nn.ReLU(inplace=True),
            nn.Linear(d_model, d_model),
            nn.LayerNorm(d_model),
            nn.ReLU(inplace=True),
            nn.Linear(d_model, 2 + 3 + 3 + 2),
        )

    def forward(self, features: torch.Tensor, base_xyz: torch.Tensor) -> QuadPrediction:
        """(B, Q, d), (B, Q, 3) -> QuadPrediction with (B, Q, ...) fields."""
        raw = self.mlp(features)
        score_logits, offset, raw_normal, raw_size = raw.split((2, 3, 3, 2), dim=-1)
        return QuadPrediction(
            score_logits=score_logits,
            center=base_xyz + offset,
            normal=horizontal_unit_normal(raw_normal),
            # softplus: positive and smooth, without exp's blow-up for large raw values.
            size=F.softplus(raw_size) + _MIN_SIZE,
        )


def horizontal_unit_normal(raw: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3): n_z forced to 0 and (n_x, n_y) normalised PER QUAD.

    The reference divided by the norm of the whole batch tensor; this is the fix.
    A raw vector with no horizontal extent maps to +x (no NaN, no huge gradient).
    """
    xy = raw[..., :2]
    norm = xy.norm(dim=-1, keepdim=True)
    unit_xy = xy / norm.clamp_min(_NORMAL_EPS)
    fallback = torch.tensor([1.0, 0.0], dtype=raw.dtype, device=raw.device).expand_as(unit_xy)
    unit_xy = torch.where(norm > _NORMAL_EPS, unit_xy, fallback)
    return torch.cat([unit_xy, torch.zeros_like(raw[..., 2:])], dim=-1)


class PositionEmbedding(nn.Module):
    """Learned xyz embedding (B, M, 3) -> (B, M, d), one per decoder layer and role."""

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(3, d_model), nn.ReLU(inplace=True), nn.Linear(d_model, d_model)
        )

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.mlp(xyz)


class DecoderLayer(nn.Module):
    """Post-norm layer: self-attention over the quads, cross-attention to the seeds, FFN."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(
            d_model, num_heads, dropout=dropout, batch_first=True
        )
        self.cross_attn = nn.MultiheadAttention(
            d_model, num_heads, dropout=dropout, batch_first=True
        )
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_dim),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(ffn_dim, d_model),
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d_model) for _ in range(3))
        self.dropouts = nn.ModuleList(nn.Dropout(dropout) for _ in range(3))
        self.query_pos = PositionEmbedding(d_model)
        self.key_pos = PositionEmbedding(d_model)

    def forward(
        self,
        query: torch.Tensor,
        query_xyz: torch.Tensor,
        memory: torch.Tensor,
        memory_xyz: torch.Tensor,
    ) -> torch.Tensor:
        """(B, Q, d), (B, Q, 3), (B, S, d), (B, S, 3) -> (B, Q, d)."""
        query_pos = self.query_pos(query_xyz)
        key_pos = self.key_pos(memory_xyz)
        q = query + query_pos
        attended = self.self_attn(q, q, query, need_weights=False)[0]
        query = self.norms[0](query + self.dropouts[0](attended))
        attended = self.cross_attn(query + query_pos, memory + key_pos, memory, need_weights=False)[
            0
        ]
        query = self.norms[1](query + self.dropouts[1](attended))
        return self.norms[2](query + self.dropouts[2](self.ffn(query)))


class PQTransformer(nn.Module):
    """The layout estimator.  ``forward(points (B, N, 3)) -> LayoutOutput``."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        levels = config.set_abstraction
        if len(levels) < 2:
            raise ValueError("PQTransformer: at least two set-abstraction levels (seeds = level 2)")
        self.config = config
        self.set_abstraction = nn.ModuleList()
        widths = [0]  # the input has xyz only, no per-point features
        for level in levels:
            sa = SetAbstraction(widths[-1], level)
            self.set_abstraction.append(sa)
            widths.append(sa.out_channels)
        # Feature propagation from the deepest level back to level 2 (the seeds): two layers
        # for the four reference levels, as VoteNet / PQ-Transformer.
        self.feature_propagation = nn.ModuleList()
        coarse = widths[-1]
        for level in range(len(levels) - 1, 1, -1):
            fp = FeaturePropagation(coarse, widths[level], (config.fp_channels, config.fp_channels))
            self.feature_propagation.append(fp)
            coarse = fp.out_channels
        # With two levels only there is no FP layer; project level 2 to the seed width.
        self.seed_proj = (
            nn.Linear(coarse, config.fp_channels) if coarse != config.fp_channels else nn.Identity()
        )
        self.feature_proj = nn.Linear(config.fp_channels, config.d_model)
        self.proposal_head = QuadHead(config.d_model)
        self.decoder = nn.ModuleList(
            DecoderLayer(config.d_model, config.num_heads, config.ffn_dim, config.dropout)
            for _ in range(config.num_layers)
        )
        self.heads = nn.ModuleList(QuadHead(config.d_model) for _ in range(config.num_layers))

    def plan_sampling(
        self, points: torch.Tensor, start: torch.Tensor | None = None
    ) -> SamplingPlan:
        """(B, N, 3) -> SamplingPlan for this model's config (see ``plan_sampling``)."""
        return plan_sampling(points, self.config, start)

    def forward(self, points: torch.Tensor, plan: SamplingPlan | None = None) -> LayoutOutput:
        """(B, N, 3) float -> LayoutOutput with L + 1 heads of (B, Q, ...) quads.

        ``plan`` (from ``plan_sampling`` on the same points) skips the sampling.
        """
        if plan is None:
            plan = self.plan_sampling(points)
        xyz_levels, feature_levels = [points], [None]
        for sa, centers, groups in zip(
            self.set_abstraction, plan.center_idx, plan.group_idx, strict=True
        ):
            xyz, features = sa(xyz_levels[-1], feature_levels[-1], centers, groups)
            xyz_levels.append(xyz)
            feature_levels.append(features)
        features = feature_levels[-1]
        for fp, level in zip(
            self.feature_propagation, range(len(xyz_levels) - 2, 1, -1), strict=True
        ):
            features = fp(xyz_levels[level], xyz_levels[level + 1], feature_levels[level], features)
        seed_xyz = xyz_levels[2]  # (B, S, 3)
        seed_features = self.feature_proj(self.seed_proj(features))  # (B, S, d)

        proposal_xyz = gather_points(seed_xyz, plan.proposal_idx)  # (B, Q, 3)
        query = gather_points(seed_features, plan.proposal_idx)  # (B, Q, d)
        heads = [self.proposal_head(query, proposal_xyz)]
        for layer, head in zip(self.decoder, self.heads, strict=True):
            # Iterative refinement: this layer's query positions are the previous head's
            # centres, detached so each head's gradient does not flow through the positions.
            query_xyz = heads[-1].center.detach()
            query = layer(query, query_xyz, seed_features, seed_xyz)
            heads.append(head(query, query_xyz))
        return LayoutOutput(heads=tuple(heads), seed_xyz=seed_xyz, proposal_xyz=proposal_xyz)


def build_model(config: ModelConfig) -> PQTransformer:
    """The model for one ``[model]`` section."""
    return PQTransformer(config)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def run_model_info(args: argparse.Namespace) -> None:
    """``omnipq model-info [--preset small|paper]``: parameter counts per preset."""
    names = [args.preset] if getattr(args, "preset", None) else ["small", "paper"]
    print("| preset | points | SA centres | seeds | proposals | d_model | layers | parameters |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        config = ModelConfig(preset=name, **model_preset(name))
        model = build_model(config)
        centres = "/".join(str(level.num_centers) for level in config.set_abstraction)
        print(
            f"| {name} | {config.num_points} | {centres} | {config.set_abstraction[1].num_centers} "
            f"| {config.num_proposals} | {config.d_model} | {config.num_layers} "
            f"| {count_parameters(model):,} |"
        )
