"""PointNet++ operators and layers in plain torch (no compiled extensions).

Every op is batched, runs on whatever device its inputs live on, and follows the
semantics of the reference CUDA ops (VoteNet / PQ-Transformer ``pointnet2``).
Features are channels-last, ``(B, N, C)``, at every public boundary.

Glossary: B batch, N input points, S sampled centres, k neighbours, C channels.
"""

from __future__ import annotations

import torch
from torch import nn

from omnipq.config import SetAbstractionConfig

# Upper bound on the elements of one (B, chunk, N) distance block in the ball query,
# so the paper config (2 x 2048 centres x 40k points) does not need 0.6 GB at once.
_BALL_QUERY_BLOCK = 1 << 24


@torch.no_grad()
def farthest_point_sample(
    xyz: torch.Tensor, num_samples: int, start: torch.Tensor | None = None
) -> torch.Tensor:
    """Iterative farthest point sampling.  (B, N, 3) -> (B, S) long, S = ``num_samples``.

    ``start`` (B,) long is the first index per scan (default 0). Each step keeps the
    running minimum squared distance to the chosen set and takes one argmax, as the
    reference CUDA kernel does; ties go to the lowest index.
    """
    batch, num_points, _ = xyz.shape
    if num_samples > num_points:
        raise ValueError(f"farthest_point_sample: {num_samples} samples from {num_points} points")
    # Coordinates as three contiguous (B, N) planes: the per-step distance is then three
    # fused in-place sub/addcmul passes into preallocated buffers, which on CPU is ~2x
    # faster than ((xyz - c) ** 2).sum(-1) and avoids all per-step allocation but argmax.
    planes = xyz.detach().permute(2, 0, 1).contiguous()  # (3, B, N)
    x0, x1, x2 = planes[0], planes[1], planes[2]
    flat = planes.reshape(3, batch * num_points)
    offset = torch.arange(batch, device=xyz.device) * num_points
    if start is None:
        farthest = torch.zeros(batch, dtype=torch.long, device=xyz.device)
    else:
        farthest = start.to(device=xyz.device, dtype=torch.long).clone()
    min_dist = torch.full((batch, num_points), float("inf"), dtype=xyz.dtype, device=xyz.device)
    dist = torch.empty_like(min_dist)
    tmp = torch.empty_like(min_dist)
    chosen = []
    for _ in range(num_samples):
        chosen.append(farthest)
        center = flat[:, farthest + offset].unsqueeze_(-1)  # (3, B, 1)
        torch.sub(x0, center[0], out=dist)
        dist.mul_(dist)
        torch.sub(x1, center[1], out=tmp)
        dist.addcmul_(tmp, tmp)
        torch.sub(x2, center[2], out=tmp)
        dist.addcmul_(tmp, tmp)
        torch.minimum(min_dist, dist, out=min_dist)
        farthest = min_dist.argmax(-1)
    return torch.stack(chosen, dim=1)


@torch.no_grad()
def ball_query(
    xyz: torch.Tensor, centers: torch.Tensor, radius: float, num_neighbors: int
) -> torch.Tensor:
    """Neighbours within ``radius``.  (B, N, 3), (B, S, 3) -> (B, S, k) long, k = ``num_neighbors``.

    Reference semantics: the first k points (in index order) with squared distance
    < radius^2; slots beyond the neighbours found repeat the first one found. Centres are
    points of ``xyz`` so at least one neighbour exists (a centre with none gets index 0).
    """
    batch, num_points, _ = xyz.shape
    num_centers = centers.shape[1]
    k = min(num_neighbors, num_points)
    # Rank key = the point's own index inside the ball, N + index outside: the k smallest
    # keys are then exactly the first k neighbours in index order (topk beats a full sort),
    # built in place in the distance buffer.
    index_key = torch.arange(num_points, device=xyz.device, dtype=xyz.dtype)
    outside = float(num_points)
    chunk = max(1, _BALL_QUERY_BLOCK // max(1, batch * num_points))
    pieces = []
    for lo in range(0, num_centers, chunk):
        key = _squared_distances(centers[:, lo : lo + chunk], xyz)  # (B, s, N)
        key.ge_(radius * radius).mul_(outside).add_(index_key)
        first_k = key.topk(k, dim=-1, largest=False, sorted=True).values  # (B, s, k)
        first = first_k[..., :1]
        first = torch.where(first >= outside, 0.0, first)
        pieces.append(torch.where(first_k >= outside, first, first_k))
    idx = torch.cat(pieces, dim=1).long()
    if k < num_neighbors:
        idx = torch.cat([idx, idx[..., :1].expand(-1, -1, num_neighbors - k)], dim=-1)
    return idx


def _squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, n, 3), (B, m, 3) -> (B, n, m) squared Euclidean distances, >= 0.

    The |a|^2 - 2 a.b + |b|^2 matmul form (4x faster on CPU than direct differences).
    Both sets are first shifted by the mean of ``b`` so room-scale coordinates do not
    cancel badly in float32 (error ~1e-6 m^2 for a 10 m room).
    """
    shift = b.mean(dim=1, keepdim=True)
    a = a - shift
    b = b - shift
    sq = torch.baddbmm((a * a).sum(-1, keepdim=True), a, b.transpose(1, 2), alpha=-2.0)
    return sq.add_((b * b).sum(-1).unsqueeze(1)).clamp_min_(0.0)


def _squared_distances_exact(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, n, 3), (B, m, 3) -> (B, n, m) squared distances from direct differences.

    Exact zero for coincident points (the matmul form leaves ~1e-6, i.e. 1e-3 m after the
    square root, which matters for inverse-distance weights); used where n x m is small.
    """
    diff = a.unsqueeze(2) - b.unsqueeze(1)  # (B, n, m, 3)
    return (diff * diff).sum(-1)


def gather_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Pick rows per scan.  (B, N, C), (B, ...) long -> (B, ..., C). Differentiable in features.

    ``index_select``, not ``flat[index]``: on the CPU the backward of advanced indexing adds
    the gradients of repeated rows with atomic float adds across threads, so with more than
    one torch thread its last bits can change from run to run (whenever two threads add
    into the same rows at once); ``index_select``'s backward adds them in index order, bit
    for bit the one-thread result, and the gather itself is faster
    (``benchmarks/bench_gather.py``).
    """
    batch, num_points, channels = features.shape
    offset = (torch.arange(batch, device=idx.device) * num_points).view(
        batch, *([1] * (idx.dim() - 1))
    )
    flat = features.reshape(batch * num_points, channels)
    return torch.index_select(flat, 0, (idx + offset).reshape(-1)).view(*idx.shape, channels)


def three_nn_interpolate(
    unknown: torch.Tensor, known: torch.Tensor, known_feats: torch.Tensor
) -> torch.Tensor:
    """Inverse-distance interpolation from the 3 nearest known points.

    (B, n, 3), (B, m, 3), (B, m, C) -> (B, n, C). Weights 1 / (d + 1e-8), d the Euclidean
    distance, normalised to sum to 1 (the reference ``three_nn`` + ``three_interpolate``).
    """
    k = min(3, known.shape[1])
    with torch.no_grad():
        sq_dist, idx = _squared_distances_exact(unknown, known).topk(
            k, dim=-1, largest=False
        )  # (B, n, k)
        weight = 1.0 / (sq_dist.clamp_min(0).sqrt() + 1e-8)
        weight = weight / weight.sum(-1, keepdim=True)
    neighbours = gather_points(known_feats, idx)  # (B, n, k, C)
    return (neighbours * weight.unsqueeze(-1).to(neighbours.dtype)).sum(dim=2)


def _num_groups(channels: int) -> int:
    """GroupNorm groups: 16 channels per group where the width allows it."""
    return max(1, channels // 16) if channels % 16 == 0 else 1


class PointwiseMLP(nn.Module):
    """Per-point MLP, (1x1 linear, GroupNorm, ReLU) per width.  (B, C_in, M) -> (B, C_out, M).

    GroupNorm, not the reference BatchNorm: it keeps no running statistics, so the EMA
    teacher's buffers cannot drift apart across DDP ranks (there are none), train and eval
    mode normalise alike, and batch 2 (the paper model on a CPU) is not too small to
    normalise. Statistics are per scan over all its points, like BatchNorm at batch 1.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...]):
        super().__init__()
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        for width in widths:
            self.linears.append(nn.Linear(in_channels, width, bias=False))
            self.norms.append(nn.GroupNorm(_num_groups(width), width))
            in_channels = width
        self.out_channels = in_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[0]
        for linear, norm in zip(self.linears, self.norms, strict=True):
            # Channels-first bmm with the weight broadcast over the batch: measured 2.7x
            # faster (forward + backward) on CPU than Linear on channels-last + transposes
            # into GroupNorm, and faster than Conv1d(k=1).
            weight = linear.weight.unsqueeze(0).expand(batch, -1, -1)  # (B, C_out, C_in)
            x = torch.relu_(norm(torch.bmm(weight, x)))
        return x


class SetAbstraction(nn.Module):
    """Single-scale-grouping set abstraction: FPS, ball query, PointNet, max-pool."""

    def __init__(self, in_channels: int, config: SetAbstractionConfig):
        super().__init__()
        self.config = config
        # +3: the centre-relative xyz of each neighbour, divided by the radius.
        self.mlp = PointwiseMLP(in_channels + 3, tuple(config.mlp))
        self.out_channels = self.mlp.out_channels

    def sample(
        self, xyz: torch.Tensor, start: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The coordinate-only part.  (B, N, 3) -> centre indices (B, S), neighbours (B, S, k)."""
        center_idx = farthest_point_sample(xyz, self.config.num_centers, start)
        centers = gather_points(xyz, center_idx)
        group_idx = ball_query(xyz, centers, self.config.radius, self.config.num_neighbors)
        return center_idx, group_idx

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None,
        center_idx: torch.Tensor | None = None,
        group_idx: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3), (B, N, C) or None -> centres (B, S, 3), features (B, S, C_out).

        ``center_idx`` (B, S) / ``group_idx`` (B, S, k) may come precomputed (they depend
        on the coordinates only); otherwise they are sampled here.
        """
        if center_idx is None or group_idx is None:
            center_idx, group_idx = self.sample(xyz)
        batch, num_centers, k = group_idx.shape
        new_xyz = gather_points(xyz, center_idx)  # (B, S, 3)
        grouped = (gather_points(xyz, group_idx) - new_xyz.unsqueeze(2)) / self.config.radius
        if features is not None:
            grouped = torch.cat([grouped, gather_points(features, group_idx)], dim=-1)
        # (B, S, k, C) -> (B, C, S * k) for the shared MLP, then max over the k neighbours.
        x = grouped.reshape(batch, num_centers * k, -1).transpose(1, 2).contiguous()
        x = self.mlp(x).view(batch, self.out_channels, num_centers, k).amax(dim=-1)  # (B, C, S)
        return new_xyz, x.transpose(1, 2).contiguous()


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto finer points, concatenate the skip features, MLP."""

    def __init__(self, coarse_channels: int, skip_channels: int, widths: tuple[int, ...]):
        super().__init__()
        self.mlp = PointwiseMLP(coarse_channels + skip_channels, widths)
        self.out_channels = self.mlp.out_channels

    def forward(
        self,
        fine_xyz: torch.Tensor,
        coarse_xyz: torch.Tensor,
        fine_features: torch.Tensor | None,
        coarse_features: torch.Tensor,
    ) -> torch.Tensor:
        """(B, n, 3), (B, m, 3), (B, n, C_skip) or None, (B, m, C) -> (B, n, C_out)."""
        x = three_nn_interpolate(fine_xyz, coarse_xyz, coarse_features)
        if fine_features is not None:
            x = torch.cat([x, fine_features], dim=-1)
        return self.mlp(x.transpose(1, 2).contiguous()).transpose(1, 2).contiguous()


__all__ = [
    "FeaturePropagation",
    "PointwiseMLP",
    "SetAbstraction",
    "ball_query",
    "farthest_point_sample",
    "gather_points",
    "three_nn_interpolate",
]
