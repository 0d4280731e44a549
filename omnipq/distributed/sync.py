"""Making the EMA teacher identical on every rank.

DDP keeps the students' parameters equal, so the EMA of the parameters is
equal everywhere. The teacher's buffers are copied from each rank's student
after its local forward pass, and batch-norm running statistics differ across
ranks (each saw other scans). Before the teacher makes pseudo-labels or is
checkpointed, the buffers are gathered from all ranks and combined by the pure
functions below, which every rank evaluates on the same gathered tensors, so
the result is bit-identical across ranks.
"""

from __future__ import annotations

import hashlib

import torch
import torch.distributed as dist
from torch import nn


def pool_running_stats(
    means: torch.Tensor, variances: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance of the union of R equally sized groups.  (R, C), (R, C) -> (C,), (C,)

    With group means m_r and (biased) variances v_r: mean = E[m_r] and
    var = E[v_r] + E[m_r^2] - mean^2 (law of total variance). Computed in float64.
    """
    m = means.double()
    v = variances.double()
    mean = m.mean(dim=0)
    var = (v.mean(dim=0) + (m - mean).square().mean(dim=0)).clamp_min(0.0)
    return mean.to(means.dtype), var.to(variances.dtype)


def batch_norm_layers(module: nn.Module) -> list[nn.modules.batchnorm._NormBase]:
    """The layers holding running statistics, in module order."""
    return [
        m
        for m in module.modules()
        if isinstance(m, nn.modules.batchnorm._NormBase) and m.running_mean is not None
    ]


def _all_gather(tensor: torch.Tensor) -> torch.Tensor:
    """(...) on each rank -> (R, ...) on every rank, in rank order."""
    parts = [torch.empty_like(tensor) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, tensor.contiguous())
    return torch.stack(parts)


@torch.no_grad()
def synchronize_teacher_buffers(teacher: nn.Module) -> None:
    """In place, collective: pooled batch-norm statistics, rank 0's other buffers.

    Every rank must call this at the same point (it is a collective).
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return
    pooled: set[int] = set()
    for layer in batch_norm_layers(teacher):
        mean, var = pool_running_stats(
            _all_gather(layer.running_mean), _all_gather(layer.running_var)
        )
        layer.running_mean.copy_(mean)
        layer.running_var.copy_(var)
        pooled.update((id(layer.running_mean), id(layer.running_var)))
    for buffer in teacher.buffers():
        if id(buffer) not in pooled:
            dist.broadcast(buffer, src=0)


def module_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names, dtypes and bytes), for equality checks."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        digest.update(name.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def gather_objects(value: object) -> list:
    """Collective: one picklable object from each rank, on every rank (rank order)."""
    if not (dist.is_available() and dist.is_initialized()):
        return [value]
    out: list = [None] * dist.get_world_size()
    dist.all_gather_object(out, value)
    return out


def gather_strings(value: str) -> list[str]:
    """Collective: one string from each rank, on every rank."""
    return [str(v) for v in gather_objects(value)]
