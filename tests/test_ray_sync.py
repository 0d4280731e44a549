"""Teacher buffer pooling: the pure math against numpy, the collective on a real gloo group."""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from omnipq.distributed.sync import module_digest, pool_running_stats, synchronize_teacher_buffers


def test_pooled_stats_equal_the_stats_of_the_union():
    rng = np.random.default_rng(0)
    groups = [rng.normal(loc=r, scale=1 + r, size=(50, 6)) for r in range(3)]  # R=3, C=6
    means = torch.tensor(np.stack([g.mean(0) for g in groups]))
    variances = torch.tensor(np.stack([g.var(0) for g in groups]))  # biased, like the union's
    mean, var = pool_running_stats(means, variances)
    union = np.concatenate(groups)
    np.testing.assert_allclose(mean.numpy(), union.mean(0), rtol=1e-12)
    np.testing.assert_allclose(var.numpy(), union.var(0), rtol=1e-12)


def test_pooled_stats_of_identical_ranks_are_unchanged():
    m, v = torch.rand(1, 5).repeat(4, 1), torch.rand(1, 5).repeat(4, 1) + 0.1
    mean, var = pool_running_stats(m, v)
    torch.testing.assert_close(mean, m[0])
    torch.testing.assert_close(var, v[0])


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 8), nn.BatchNorm1d(8), nn.ReLU(), nn.Linear(8, 2))


def _worker(rank: int, world: int, port: int, queue) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    teacher = _net().train()
    with torch.no_grad():  # each rank's running stats from its own data
        teacher(torch.randn(64, 3, generator=torch.Generator().manual_seed(rank)) * (rank + 1))
    before = module_digest(teacher)
    synchronize_teacher_buffers(teacher)
    bn = teacher[1]
    # numpy arrays travel by value: a torch tensor would travel as a shared-memory file
    # descriptor that dies with this process if it exits before the parent reads the queue.
    queue.put(
        (rank, before, module_digest(teacher), bn.running_mean.numpy(), bn.running_var.numpy())
    )
    dist.destroy_process_group()


@pytest.mark.slow
def test_teacher_buffers_bit_identical_after_sync():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(r, 2, port, queue)) for r in range(2)]
    for p in procs:
        p.start()
    rows = sorted(queue.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    (_, before0, after0, mean0, var0), (_, before1, after1, mean1, var1) = rows
    assert before0 != before1  # the ranks had drifted apart
    assert after0 == after1  # and are bit-identical after pooling
    # Independent reference: recompute each rank's stats in this process and pool them.
    stats = []
    for rank in range(2):
        net = _net().train()
        with torch.no_grad():
            net(torch.randn(64, 3, generator=torch.Generator().manual_seed(rank)) * (rank + 1))
        stats.append((net[1].running_mean.double().numpy(), net[1].running_var.double().numpy()))
    means = np.stack([s[0] for s in stats])
    variances = np.stack([s[1] for s in stats])
    expected_mean = means.mean(0)
    expected_var = variances.mean(0) + ((means - expected_mean) ** 2).mean(0)
    np.testing.assert_allclose(mean0, expected_mean, rtol=1e-5)
    np.testing.assert_allclose(var0, expected_var, rtol=1e-5)
