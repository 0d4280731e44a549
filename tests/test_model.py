"""PQTransformer: shapes, output invariants, order independence, gradients, determinism."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import torch

from omnipq.config import ModelConfig, SetAbstractionConfig, model_preset
from omnipq.model.output import LayoutOutput
from omnipq.model.pq_transformer import (
    SamplingPlan,
    build_model,
    count_parameters,
    horizontal_unit_normal,
    plan_sampling,
    run_model_info,
    stack_plans,
)


def tiny_config(**overrides) -> ModelConfig:
    """A debug-size model that runs in well under a second."""
    values = dict(
        num_points=512,
        set_abstraction=(
            SetAbstractionConfig(128, 0.5, 8, (16, 16)),
            SetAbstractionConfig(64, 0.8, 8, (32, 32)),
            SetAbstractionConfig(32, 1.2, 8, (32, 32)),
            SetAbstractionConfig(16, 1.6, 8, (32, 32)),
        ),
        fp_channels=32,
        num_proposals=16,
        d_model=32,
        num_layers=2,
        num_heads=4,
        ffn_dim=64,
        dropout=0.1,
    )
    values.update(overrides)
    return ModelConfig(**values)


def room_points(batch: int, num: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, num, 3, generator=generator) * torch.tensor([6.0, 5.0, 3.0])


def check_output(out: LayoutOutput, config: ModelConfig, batch: int) -> None:
    seeds = config.set_abstraction[1].num_centers
    q = config.num_proposals
    assert len(out.heads) == config.num_layers + 1
    assert out.seed_xyz.shape == (batch, seeds, 3)
    assert out.proposal_xyz.shape == (batch, q, 3)
    for head in out.heads:
        assert head.score_logits.shape == (batch, q, 2)
        assert head.center.shape == (batch, q, 3)
        assert head.normal.shape == (batch, q, 3)
        assert head.size.shape == (batch, q, 2)
        torch.testing.assert_close(head.normal.norm(dim=-1), torch.ones(batch, q))
        assert torch.all(head.normal[..., 2] == 0)
        assert torch.all(head.size > 0)
    assert out.final.as_quads().shape == (batch, q, 9)


def test_tiny_model_shapes_and_invariants():
    config = tiny_config()
    torch.manual_seed(0)
    model = build_model(config).eval()
    with torch.no_grad():
        out = model(room_points(2, config.num_points))
    check_output(out, config, 2)


def test_small_preset_shapes():
    config = ModelConfig(**model_preset("small"))
    torch.manual_seed(0)
    model = build_model(config).eval()
    with torch.no_grad():
        out = model(room_points(1, config.num_points))
    check_output(out, config, 1)


@pytest.mark.slow
def test_paper_preset_shapes_at_reduced_points():
    # 4096 input points instead of 40k keep it a few seconds; every layer is paper-size.
    config = dataclasses.replace(ModelConfig(**model_preset("paper")), num_points=4096)
    torch.manual_seed(0)
    model = build_model(config).eval()
    with torch.no_grad():
        out = model(room_points(1, config.num_points))
    check_output(out, config, 1)


def test_seeds_and_proposals_are_input_points():
    config = tiny_config()
    model = build_model(config).eval()
    points = room_points(1, config.num_points)
    with torch.no_grad():
        out = model(points)
    # Each seed and proposal is one of the input points (FPS only ever selects).
    for xyz in (out.seed_xyz[0], out.proposal_xyz[0]):
        assert (xyz[:, None] == points[0][None]).all(-1).any(-1).all()


def _permute_plan(plan: SamplingPlan, perm: torch.Tensor) -> SamplingPlan:
    """Re-express the level-1 indices for the input stored in order ``points[:, perm]``."""
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(len(perm))
    center = (inverse[plan.center_idx[0]],) + plan.center_idx[1:]
    group = (inverse[plan.group_idx[0]],) + plan.group_idx[1:]
    return SamplingPlan(center, group, plan.proposal_idx)


def test_output_does_not_depend_on_input_storage_order():
    # FPS depends on the order (start index, ties), so the same sampling is imposed through
    # the plan; everything learned must then be exactly order independent.
    config = tiny_config()
    torch.manual_seed(0)
    model = build_model(config).eval()
    points = room_points(2, config.num_points, seed=1)
    perm = torch.randperm(config.num_points, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        plan = model.plan_sampling(points)
        ref = model(points, plan)
        out = model(points[:, perm], _permute_plan(plan, perm))
    for a, b in zip(ref.heads, out.heads, strict=True):
        for x, y in zip(a, b, strict=True):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_gradient_reaches_every_parameter():
    config = tiny_config(dropout=0.0)
    torch.manual_seed(0)
    model = build_model(config).train()
    out = model(room_points(2, config.num_points))
    loss = sum(
        h.score_logits.sum() + h.center.sum() + h.normal[..., :2].pow(3).sum() + h.size.sum()
        for h in out.heads
    )
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_cpu_determinism_with_fixed_seed():
    config = tiny_config()
    points = room_points(2, config.num_points, seed=2)
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = build_model(config).train()  # dropout active: the seed must fix it too
        out = model(points)
        out.final.as_quads().sum().backward()
        outs.append((out, [p.grad.clone() for p in model.parameters() if p.grad is not None]))
    (a, grads_a), (b, grads_b) = outs
    for x, y in zip(a.final, b.final, strict=True):
        assert torch.equal(x, y)
    assert all(torch.equal(x, y) for x, y in zip(grads_a, grads_b, strict=True))


def test_horizontal_unit_normal_is_per_quad_and_safe_at_zero():
    raw = torch.tensor([[3.0, 4.0, 7.0], [0.0, 0.0, 1.0], [-1e-3, 0.0, 0.0]], requires_grad=True)
    normal = horizontal_unit_normal(raw)
    torch.testing.assert_close(
        normal, torch.tensor([[0.6, 0.8, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    )
    normal.sum().backward()
    assert torch.isfinite(raw.grad).all()


def test_two_level_backbone_has_no_fp_layer():
    config = tiny_config(set_abstraction=tiny_config().set_abstraction[:2], fp_channels=24)
    model = build_model(config).eval()
    assert len(model.feature_propagation) == 0
    with torch.no_grad():
        check_output(model(room_points(1, config.num_points)), config, 1)


def test_count_parameters_and_model_info(capsys):
    # The paper preset's decoder against the closed form of the reference's sizes: 6 layers
    # of d_model 288 with FFN 2048, each a self- and a cross-attention (4 d^2 + 4 d each),
    # the FFN, 3 layer norms and two xyz position MLPs (3 -> d -> d), one for the queries and
    # one for the keys.
    d, ffn = 288, 2048
    attention = 4 * d * d + 4 * d
    position = (3 * d + d) + (d * d + d)
    layer = 2 * attention + (d * ffn + ffn + ffn * d + d) + 3 * 2 * d + 2 * position
    paper = build_model(ModelConfig(**model_preset("paper")))
    assert count_parameters(paper.decoder) == 6 * layer == 12_110_016
    # Only trainable scalars count.
    model = build_model(tiny_config())
    total = sum(p.numel() for p in model.parameters())
    assert count_parameters(model) == total
    frozen = next(iter(model.heads.parameters()))
    frozen.requires_grad_(False)
    assert count_parameters(model) == total - frozen.numel()
    run_model_info(argparse.Namespace(preset=None))
    printed = capsys.readouterr().out
    for name in ("small", "paper"):
        config = ModelConfig(**model_preset(name))
        assert f"{count_parameters(build_model(config)):,}" in printed


def test_per_scan_plans_stack_to_the_batch_plan_and_change_nothing():
    config = tiny_config()
    torch.manual_seed(0)
    model = build_model(config).eval()
    points = room_points(3, config.num_points, seed=4)
    start = torch.tensor([0, 7, 99])
    batch_plan = model.plan_sampling(points, start)
    stacked = stack_plans(
        [plan_sampling(points[i : i + 1], config, start[i : i + 1]) for i in range(3)]
    )
    for a, b in zip(batch_plan, stacked, strict=True):
        for x, y in zip(
            a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,), strict=True
        ):
            assert torch.equal(x, y)
    assert torch.all(batch_plan.center_idx[0][:, 0] == start)
    with torch.no_grad():
        torch.testing.assert_close(
            model(points, stacked).final.center, model(points, batch_plan).final.center
        )
        torch.testing.assert_close(
            model(points[:1]).final.center, model(points[:1], stacked_first(stacked)).final.center
        )


def stacked_first(plan: SamplingPlan) -> SamplingPlan:
    return SamplingPlan(
        tuple(c[:1] for c in plan.center_idx),
        tuple(g[:1] for g in plan.group_idx),
        plan.proposal_idx[:1],
    )


def box_room(num_points: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the 6 faces of a 5 x 4 x 2.7 m room, and its 4 walls (N, 3), (4, 8)."""
    generator = torch.Generator().manual_seed(seed)
    size = torch.tensor([5.0, 4.0, 2.7])
    points = torch.rand(num_points, 3, generator=generator) * size
    face = torch.randint(0, 6, (num_points,), generator=generator)
    axis, side = face // 2, (face % 2).float()
    points[torch.arange(num_points), axis] = side * size[axis]
    walls = torch.tensor(
        [
            [0.0, 2.0, 1.35, 1, 0, 0, 4.0, 2.7],
            [5.0, 2.0, 1.35, -1, 0, 0, 4.0, 2.7],
            [2.5, 0.0, 1.35, 0, 1, 0, 5.0, 2.7],
            [2.5, 4.0, 1.35, 0, -1, 0, 5.0, 2.7],
        ]
    )
    return points, walls


@pytest.mark.slow
def test_small_preset_fits_the_walls_of_a_room():
    from omnipq.config import LossConfig
    from omnipq.losses.supervised import layout_loss

    config = ModelConfig(**model_preset("small"))
    torch.manual_seed(0)
    model = build_model(config).train()
    rooms = [box_room(config.num_points, seed=0)]
    points = torch.stack([r[0] for r in rooms])
    walls = torch.stack([r[1] for r in rooms])
    mask = torch.ones(1, 4, dtype=torch.bool)
    labelled = torch.ones(1, dtype=torch.bool)
    plan = model.plan_sampling(points)
    optim = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=5e-4)
    losses = []
    for _ in range(30):
        loss = layout_loss(model(points, plan), walls, mask, labelled, LossConfig())
        optim.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        optim.step()
        losses.append(loss)
    # Centre + normal + size of the positives must be learnt, not just the score prior.
    first, last = losses[0], losses[-1]
    assert last.total < 0.3 * first.total
    assert last.center + last.size < 0.2 * (first.center + first.size)
