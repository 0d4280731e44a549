"""The shared train step on a tiny model: every method, the EMA, the QMT and GMF terms."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from omnipq.config import (
    AugmentConfig,
    ConfigError,
    DataConfig,
    JobConfig,
    ModelConfig,
    OptimConfig,
    SemiConfig,
    TrainConfig,
    model_preset,
    uses_unlabelled,
    validate_config,
)
from omnipq.data.batch import collate_scans
from omnipq.data.scan import Scan, validate_scan
from omnipq.geometry.quads import quads_from_segment
from omnipq.semi.ema import ema_momentum
from omnipq.semi.qmt import sigmoid_rampup
from omnipq.semi.refiner import InProcessRefiner, PseudoLabelBank, RefinedQuad
from omnipq.training.data import StepInputStream, ViewCache
from omnipq.training.records import StepInputs
from omnipq.training.state import build_train_state, step_generator
from omnipq.training.step import (
    MAX_SKIPPED_STEPS_IN_A_ROW,
    DivergedError,
    pseudo_label_loss,
    train_step,
)

METHODS = (
    "supervised",
    "qmt",
    pytest.param("gmf", marks=pytest.mark.slow),  # the mixture fit takes a few seconds
    pytest.param("qmt_gmf", marks=pytest.mark.slow),
)
NO_AUGMENT = AugmentConfig(flip=False, rotate=False, scale=False)


def tiny_config(
    method: str = "qmt", dropout: float = 0.1, augment: AugmentConfig | None = None
) -> JobConfig:
    model = ModelConfig(preset="tiny", **{**model_preset("tiny"), "dropout": dropout})
    return JobConfig(
        model=model,
        data=DataConfig(augment=augment or AugmentConfig()),
        optim=OptimConfig(lr=2e-3, decoder_lr=1e-3),
        semi=SemiConfig(method=method, gmf_min_points=20, qmt_rampup_steps=10),
        train=TrainConfig(num_steps=20, batch_size=2),
    )


def box_room(
    rng: np.random.Generator, scan_id: str, labelled: bool = True, num_points: int = 1024
) -> Scan:
    """A rectangular room: points on 4 walls, floor and ceiling, with inward normals."""
    sx, sy = rng.uniform(3.0, 6.0, size=2)
    height = float(rng.uniform(2.4, 3.0))
    corners = np.array([[-sx / 2, -sy / 2], [sx / 2, -sy / 2], [sx / 2, sy / 2], [-sx / 2, sy / 2]])
    walls = np.stack(
        [quads_from_segment(corners[i], corners[(i + 1) % 4], 0.0, height) for i in range(4)]
    )
    points, normals = [], []
    per_surface = num_points // 6
    for wall, i in zip(walls, range(4), strict=True):
        u = rng.uniform(0, 1, (per_surface, 1))
        xy = corners[i] + u * (corners[(i + 1) % 4] - corners[i])
        z = rng.uniform(0, height, (per_surface, 1))
        points.append(np.hstack([xy, z]))
        normals.append(np.repeat(wall[None, 3:6], per_surface, axis=0))
    rest = num_points - 4 * per_surface
    for z, nz, count in ((0.0, 1.0, rest // 2), (height, -1.0, rest - rest // 2)):
        xy = rng.uniform(-1, 1, (count, 2)) * [sx / 2, sy / 2]
        points.append(np.hstack([xy, np.full((count, 1), z)]))
        normals.append(np.tile([0.0, 0.0, nz], (count, 1)))
    points = np.concatenate(points) + rng.normal(0, 0.005, (num_points, 3))
    return validate_scan(
        Scan(
            scan_id=scan_id,
            points=points.astype(np.float32),
            normals=np.concatenate(normals).astype(np.float32),
            walls=walls.astype(np.float32) if labelled else None,
            domain="test-box",
        )
    )


def rooms(
    num_labelled: int = 2, num_unlabelled: int = 2, seed: int = 0
) -> tuple[list[Scan], list[Scan]]:
    rng = np.random.default_rng(seed)
    labelled = [box_room(rng, f"lab{i}") for i in range(num_labelled)]
    unlabelled = [box_room(rng, f"unl{i}", labelled=False) for i in range(num_unlabelled)]
    return labelled, unlabelled


def stream_for(
    config: JobConfig, labelled, unlabelled, view_cache: ViewCache | None = None
) -> StepInputStream:
    teacher = uses_unlabelled(config.semi.method)
    return StepInputStream(
        labelled,
        unlabelled,
        num_points=config.model.num_points,
        batch_size=config.train.batch_size,
        num_unlabelled=config.train.batch_size if teacher else 0,
        with_teacher_view=teacher,
        seed=config.train.seed,
        prefetch=False,
        view_cache=view_cache,
    )


@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs_with_finite_metrics(method):
    torch.manual_seed(0)
    config = tiny_config(method)
    state = build_train_state(config, "cpu")
    stream = stream_for(config, *rooms())
    refiner, bank = InProcessRefiner(config.semi, seed=0), PseudoLabelBank()
    before = [p.detach().clone() for p in state.student.parameters()]
    for step in range(2):
        metrics = train_step(state, next(stream), config, refiner, bank, step_generator(0, step))
        assert metrics.step == step
        for name, value in metrics.as_dict().items():
            assert math.isfinite(value), (name, value)
    assert state.step == 2
    assert metrics.num_labelled == 2
    assert metrics.num_unlabelled == (0 if method == "supervised" else 2)
    assert metrics.loss > 0 and metrics.lr > 0
    changed = any(
        not torch.equal(a, p) for a, p in zip(before, state.student.parameters(), strict=True)
    )
    assert changed
    if method in ("gmf", "qmt_gmf"):
        # an untrained teacher has quads above 0.1 in every scene; sync mode misses nothing
        assert metrics.pseudo_labels_requested == 2
        assert metrics.pseudo_labels_missed == 0
        # and the refits of these seeded rooms pass (2 of 2 here): the GMF term is real.
        assert 1 <= metrics.pseudo_labels_accepted <= 2 and len(bank) >= 1
        assert metrics.gmf > 0
    else:
        assert metrics.pseudo_labels_requested == 0 and metrics.gmf == 0
    if method in ("qmt", "qmt_gmf"):
        assert metrics.qmt > 0
        assert metrics.qmt_weight == pytest.approx(config.semi.qmt_weight * sigmoid_rampup(1, 10))
    else:
        assert metrics.qmt == 0


def test_a_step_with_nan_gradients_changes_no_weight_and_a_run_of_them_stops():
    torch.manual_seed(0)
    config = tiny_config("qmt")
    state = build_train_state(config, "cpu")
    stream = stream_for(config, *rooms())
    train_step(state, next(stream), config, None, None, step_generator(0, 0))
    # A NaN in one parameter's gradient, as an overflow in one batch would give.
    poisoned = next(p for p in state.student.parameters() if p.requires_grad)
    hook = poisoned.register_hook(lambda grad: grad * float("nan"))

    def weights():
        return [
            p.detach().clone() for p in [*state.student.parameters(), *state.teacher.parameters()]
        ]

    # A deep copy: state_dict() hands back the live moment tensors AdamW updates in place.
    before, moments = weights(), copy.deepcopy(state.optimizer.state_dict()["state"])
    lr_before = state.scheduler.get_last_lr()
    metrics = train_step(state, next(stream), config, None, None, step_generator(0, 1))
    assert metrics.update_skipped and not math.isfinite(metrics.grad_norm)
    for a, b in zip(before, weights(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    after = state.optimizer.state_dict()["state"]
    for key, value in moments.items():
        for name in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(value[name], after[key][name], rtol=0, atol=0)
    # The step is consumed: the schedule and the step counter go on.
    assert state.step == 2 and state.scheduler.get_last_lr() != lr_before
    hook.remove()
    metrics = train_step(state, next(stream), config, None, None, step_generator(0, 2))
    assert not metrics.update_skipped and state.skipped_in_a_row == 0
    assert any(not torch.equal(a, b) for a, b in zip(before, weights(), strict=True))
    # A run that keeps diverging stops, naming the step and its scans.
    poisoned.register_hook(lambda grad: grad * float("nan"))
    for step in range(3, 3 + MAX_SKIPPED_STEPS_IN_A_ROW - 1):
        assert train_step(
            state, next(stream), config, None, None, step_generator(0, step)
        ).update_skipped
    with pytest.raises(DivergedError, match=r"step 12: .* 10 steps in a row .*scans: lab"):
        train_step(state, next(stream), config, None, None, step_generator(0, 12))


def test_teacher_follows_the_ema_of_the_student():
    torch.manual_seed(1)
    config = tiny_config("qmt")
    state = build_train_state(config, "cpu")
    stream = stream_for(config, *rooms())
    train_step(state, next(stream), config, None, None, step_generator(0, 0))
    # momentum 0 at step 0: the teacher is a copy of the student
    for t, s in zip(state.teacher.parameters(), state.student.parameters(), strict=True):
        torch.testing.assert_close(t, s, rtol=0, atol=0)
    teacher_before = [p.detach().clone().double() for p in state.teacher.parameters()]
    metrics = train_step(state, next(stream), config, None, None, step_generator(0, 1))
    momentum = ema_momentum(1, config.semi.ema_max_momentum)
    assert metrics.ema_momentum == momentum == 0.5
    for t, before, s in zip(
        state.teacher.parameters(), teacher_before, state.student.parameters(), strict=True
    ):
        expected = momentum * before + (1 - momentum) * s.detach().double()
        torch.testing.assert_close(t.double(), expected, rtol=0, atol=1e-6)


def test_supervised_ema_is_the_supervised_student_with_an_ema_teacher():
    """The control method: the student takes exactly the supervised steps (same inputs, same
    updates, no unlabelled scan), and its teacher is their EMA (float64 recursion)."""
    configs = [tiny_config(m, dropout=0.0) for m in ("supervised", "supervised_ema")]
    states = []
    for config in configs:
        torch.manual_seed(3)
        states.append(build_train_state(config, "cpu"))
    plain, ema = states
    assert plain.teacher is None and ema.teacher is not None
    streams = [stream_for(c, *rooms(num_unlabelled=0)) for c in configs]
    reference = None
    for step in range(3):
        for state, config, stream in zip(states, configs, streams, strict=True):
            metrics = train_step(state, next(stream), config, None, None, step_generator(0, step))
            assert metrics.num_unlabelled == 0 and metrics.qmt == 0 and metrics.gmf == 0
        for a, b in zip(plain.student.parameters(), ema.student.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        student = [p.detach().double() for p in ema.student.parameters()]
        momentum = ema_momentum(step, configs[1].semi.ema_max_momentum)
        reference = (
            student
            if reference is None
            else [
                momentum * r + (1 - momentum) * s for r, s in zip(reference, student, strict=True)
            ]
        )
        for t, r in zip(ema.teacher.parameters(), reference, strict=True):
            torch.testing.assert_close(t.double(), r, rtol=0, atol=1e-6)


def test_qmt_at_weight_zero_is_the_ema_control_but_for_the_dropout_stream():
    """The batch control of a joint grid (method qmt, qmt_weight 0): its unlabelled scans share
    the batch but not the supervised gradient (GroupNorm and LayerNorm are per scan, the loss
    is a mean over the labelled scans' positives), so with dropout off it takes the EMA
    control's steps up to float rounding. With dropout on, the masks are drawn over the whole
    batch, so the labelled scans get other masks than in the control from the first step: the
    two are one training on two random streams. Both read a view cache, as the experiments do
    (the labelled samples are the same without one too: test_view_cache.py)."""
    labelled, unlabelled = rooms(num_labelled=2, num_unlabelled=2)
    for dropout in (0.0, 0.1):
        configs = [tiny_config("supervised_ema", dropout), tiny_config("qmt", dropout)]
        configs[1] = replace(configs[1], semi=replace(configs[1].semi, qmt_weight=0.0))
        losses, weights = [], []
        for config in configs:
            torch.manual_seed(3)
            state = build_train_state(config, "cpu")
            cache = ViewCache(4, config.model.num_points, 0, "")
            stream = stream_for(config, labelled, unlabelled, cache)
            steps = [
                train_step(state, next(stream), config, None, None, step_generator(0, step))
                for step in range(3)
            ]
            unlabelled_per_step = 0 if config.semi.method == "supervised_ema" else 2
            assert [m.num_unlabelled for m in steps] == [unlabelled_per_step] * 3
            losses.append([m.supervised for m in steps])
            weights.append(torch.cat([p.detach().flatten() for p in state.student.parameters()]))
        difference = float((weights[0] - weights[1]).abs().max())
        if dropout == 0.0:
            assert losses[0] == pytest.approx(losses[1], rel=1e-5)
            assert difference < 1e-5
        else:
            assert losses[0][0] != pytest.approx(losses[1][0], rel=1e-3)
            assert difference > 1e-3


def test_the_support_term_adds_its_weighted_value_on_the_unlabelled_scenes_only():
    """semi.support_weight (an extension): the same step with and without it differs in the
    loss by exactly weight x the term, which acts on the unlabelled scenes' proposals."""
    base = tiny_config("qmt", dropout=0.0)
    weight = 0.7
    configs = [base, replace(base, semi=replace(base.semi, support_weight=weight))]
    results = []
    for config in configs:
        torch.manual_seed(5)
        state = build_train_state(config, "cpu")
        inputs = next(stream_for(config, *rooms()))
        results.append(train_step(state, inputs, config, None, None, step_generator(0, 0)))
    without, with_support = results
    assert without.support == 0 and without.support_unsupported == 0
    num_proposals = base.model.num_proposals
    # An untrained model's quads mostly float in the room: most are unsupported.
    assert 0 < with_support.support_unsupported <= with_support.num_unlabelled * num_proposals
    assert with_support.support > 0
    assert with_support.loss == pytest.approx(
        without.loss + weight * with_support.support, rel=1e-5
    )
    assert with_support.supervised == pytest.approx(without.supervised, rel=1e-6)


def test_the_support_method_trains_the_score_term_alone_with_an_ema_teacher():
    """semi.method = "support" (an extension): unlabelled scans in the batch, no QMT or GMF
    term, the support term on, the teacher the EMA of the student; without a weight it is
    a configuration error."""
    base = tiny_config("support", dropout=0.0)
    config = replace(base, semi=replace(base.semi, support_weight=0.5))
    validate_config(config)
    with pytest.raises(ConfigError, match="support_weight"):
        validate_config(base)
    torch.manual_seed(0)
    state = build_train_state(config, "cpu")
    stream = stream_for(config, *rooms())
    metrics = train_step(state, next(stream), config, None, None, step_generator(0, 0))
    assert metrics.num_unlabelled == 2 and metrics.support > 0
    assert metrics.qmt == 0 and metrics.gmf == 0 and metrics.pseudo_labels_requested == 0
    assert metrics.loss == pytest.approx(metrics.supervised + 0.5 * metrics.support, rel=1e-5)
    for t, p in zip(state.teacher.parameters(), state.student.parameters(), strict=True):
        torch.testing.assert_close(t, p)  # momentum 0 at step 0: the teacher is the student
    assert metrics.support_supported == 0
    with pytest.raises(ConfigError, match="support_keep_coverage"):
        validate_config(replace(config, semi=replace(config.semi, support_keep_coverage=0.3)))
    # The keep anchor on: the term still enters the loss as weight x term.
    anchored = replace(config, semi=replace(config.semi, support_keep_coverage=0.6))
    validate_config(anchored)
    torch.manual_seed(0)
    state = build_train_state(anchored, "cpu")
    metrics = train_step(
        state, next(stream_for(anchored, *rooms())), anchored, None, None, step_generator(0, 0)
    )
    assert metrics.support_unsupported > 0
    assert metrics.loss == pytest.approx(metrics.supervised + 0.5 * metrics.support, rel=1e-5)
    with pytest.raises(ConfigError, match="support_keep_balanced"):
        validate_config(replace(config, semi=replace(config.semi, support_keep_balanced=True)))
    balanced = replace(anchored, semi=replace(anchored.semi, support_keep_balanced=True))
    validate_config(balanced)
    torch.manual_seed(0)
    state = build_train_state(balanced, "cpu")
    metrics = train_step(
        state, next(stream_for(balanced, *rooms())), balanced, None, None, step_generator(0, 0)
    )
    assert metrics.loss == pytest.approx(metrics.supervised + 0.5 * metrics.support, rel=1e-5)


@pytest.mark.parametrize("plain", [False, True])
def test_consistency_is_zero_for_identical_teacher_and_view(plain):
    torch.manual_seed(2)
    config = tiny_config("qmt", dropout=0.0, augment=NO_AUGMENT)
    config = replace(config, semi=replace(config.semi, qmt_plain=plain))
    state = build_train_state(config, "cpu")  # the teacher starts as a copy of the student
    inputs = stream_for(config, *rooms()).batch_at(0)
    same = StepInputs(student_view=inputs.student_view, teacher_view=inputs.student_view)
    metrics = train_step(state, same, config, None, None, step_generator(0, 0))
    assert metrics.qmt == pytest.approx(0.0, abs=1e-5)
    assert metrics.teacher_student_distance == pytest.approx(0.0, abs=1e-5)
    # and it is not zero when the teacher sees another sample of the same scans
    torch.manual_seed(2)
    state = build_train_state(config, "cpu")
    metrics = train_step(state, inputs, config, None, None, step_generator(0, 0))
    assert metrics.qmt > 1e-3


def test_consistency_maps_the_teacher_by_the_students_transform():
    # Sec. III-A: the student sees T(x), the teacher's prediction on x is moved by the same T
    # (not by its inverse). Recompute the step's L_QMT from its parts and compare.
    import copy

    from omnipq.geometry.transforms import apply_to_batch, apply_to_prediction, sample_transform
    from omnipq.semi.qmt import consistency_loss

    torch.manual_seed(3)
    config = tiny_config("qmt", dropout=0.0)
    assert config.data.augment.flip and config.data.augment.rotate
    state = build_train_state(config, "cpu")
    before = copy.deepcopy(state)
    inputs = stream_for(config, *rooms()).batch_at(0)
    rng = step_generator(0, 0)
    metrics = train_step(state, inputs, config, None, None, copy.deepcopy(rng))

    view = inputs.student_view
    transforms = [sample_transform(rng, config.data.augment) for _ in range(view.size)]
    assert any(abs(t.angle) > 0.1 for t in transforms)
    student = before.student(apply_to_batch(transforms, view).points).final
    before.teacher.eval()
    with torch.no_grad():
        teacher = before.teacher(inputs.teacher_view.points).final
    everything = torch.ones(view.size, dtype=torch.bool)

    def loss(ts) -> float:
        mapped = apply_to_prediction(ts, teacher)
        return float(consistency_loss(student, mapped, sample_mask=everything).total.detach())

    assert metrics.qmt == pytest.approx(loss(transforms), rel=1e-4)
    assert metrics.qmt != pytest.approx(loss([t.inverse() for t in transforms]), rel=1e-2)


def test_pseudo_label_loss_matches_a_float64_reference():
    from omnipq.geometry.transforms import SceneTransform
    from omnipq.model.output import QuadPrediction

    rng = np.random.default_rng(4)
    num_quads = 6
    center = rng.normal(size=(2, num_quads, 3))
    normal = rng.normal(size=(2, num_quads, 3))
    normal[..., 2] = 0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    size = rng.uniform(1, 3, size=(2, num_quads, 2))
    student = QuadPrediction(
        torch.zeros(2, num_quads, 2),
        *(torch.tensor(a, dtype=torch.float32) for a in (center, normal, size)),
    )
    # Stored in the scan's own frame; this step's T flips, rotates and scales it.
    transform = SceneTransform(flip_x=True, flip_y=False, angle=0.7, scale=1.2)
    teacher = np.array([0.3, -0.2, 1.0, 0.0, 1.0, 0.0, 2.0, 2.5], np.float32)
    refined = np.array([-0.6, 0.5, 1.1, 0.6, 0.8, 0.0, 2.4, 2.2], np.float32)
    bank = PseudoLabelBank()
    bank.update(
        [
            RefinedQuad("a", 3, refined, 100, 0.0, teacher),
            RefinedQuad("b", 3, refined, 100, 0.0, teacher),
        ]
    )
    # scene 1 ("b") is masked out (labelled): only scene 0 counts
    loss, count = pseudo_label_loss(
        student, ("a", "b"), [transform, transform], bank, [True, False]
    )
    assert count == 1
    moved_teacher, moved_refined = transform.apply_quads(np.stack([teacher, refined]).astype(float))
    # Eq. (10) with Eq. (2): the student quad nearest to the teacher quad y_T, not to y_TR
    j = np.argmin(np.linalg.norm(center[0] - moved_teacher[:3], axis=-1))
    k = np.argmin(np.linalg.norm(center[0] - moved_refined[:3], axis=-1))
    assert j != k  # the data tell the two matchings apart

    def distance(i: int) -> float:  # Eq. (1)
        return (
            np.linalg.norm(center[0, i] - moved_refined[:3])
            + abs(1 - normal[0, i] @ moved_refined[3:6])
            + np.sum((size[0, i] - moved_refined[6:8]) ** 2)
        )

    assert float(loss) == pytest.approx(distance(j), rel=1e-5)
    assert float(loss) != pytest.approx(distance(k), rel=1e-3)
    empty, none = pseudo_label_loss(student, ("x", "y"), [transform, transform], bank, [True, True])
    assert none == 0 and float(empty) == 0.0
    # A label from an older teacher than min_teacher_step is not used.
    _, stale = pseudo_label_loss(
        student, ("a", "b"), [transform, transform], bank, [True, True], min_teacher_step=4
    )
    assert stale == 0


class _FailingRefiner(InProcessRefiner):
    """Every refit comes back invalid (as with too few kept points)."""

    def submit(self, requests):
        taken = super().submit(requests)
        self._done = [replace(r, quad=None) for r in self._done]
        return taken


@pytest.mark.slow
def test_synchronous_gmf_gives_no_pseudo_label_when_this_steps_refit_fails():
    """Sync mode uses this step's refits only; async mode older ones, up to an age limit."""
    config = tiny_config("gmf")
    state = build_train_state(config, "cpu")
    inputs = stream_for(config, *rooms()).batch_at(0)
    unlabelled = [
        sid
        for sid, lab in zip(
            inputs.student_view.scan_ids, inputs.student_view.labelled.tolist(), strict=True
        )
        if not lab
    ]
    assert unlabelled
    old = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0], np.float32)
    bank = PseudoLabelBank()
    bank.update([RefinedQuad(sid, -1, old, 100, 0.0, old) for sid in unlabelled])
    metrics = train_step(
        state, inputs, config, _FailingRefiner(config.semi), bank, step_generator(0, 0)
    )
    assert metrics.pseudo_labels_requested > 0 and metrics.pseudo_labels_accepted == 0
    assert metrics.gmf == 0.0  # the older label in the bank is not used
    # the asynchronous mode does use it (a refit from an earlier teacher step; unscheduled:
    # the refiner's results are taken as they come)
    async_config = replace(config, semi=replace(config.semi, gmf_async=True, gmf_delivery_lag=0))
    state = build_train_state(async_config, "cpu")
    metrics = train_step(
        state, inputs, async_config, _FailingRefiner(config.semi), bank, step_generator(0, 0)
    )
    assert metrics.gmf > 0.0
    # ... unless it is older than semi.gmf_max_label_age: at step 10 a limit of 5 steps
    # drops the step -1 label, a limit of 11 keeps it.
    for max_age, used in ((5, False), (11, True)):
        aged = replace(async_config, semi=replace(async_config.semi, gmf_max_label_age=max_age))
        state = build_train_state(aged, "cpu")
        state.step = 10
        metrics = train_step(
            state, inputs, aged, _FailingRefiner(aged.semi), bank, step_generator(0, 10)
        )
        assert (metrics.gmf > 0.0) == used, max_age


class _RecordingRefiner(InProcessRefiner):
    """Keeps what the step submits and refits nothing (the asynchronous mode polls)."""

    def submit(self, requests):
        self.requests = list(requests)
        return len(requests)


def test_the_step_refits_each_scenes_best_quad_when_told_to():
    base = tiny_config("gmf")
    # min_score 0: every quad is a candidate, so a uniform draw would rarely be the best one
    semi = replace(
        base.semi, gmf_async=True, gmf_delivery_lag=0, gmf_pick="best", gmf_min_score=0.0
    )
    config = replace(base, semi=semi)
    state = build_train_state(config, "cpu")
    inputs = stream_for(config, *rooms()).batch_at(0)
    view = inputs.teacher_view
    state.teacher.eval()
    with torch.no_grad():
        teacher = state.teacher(view.points).final
    quads = torch.cat([teacher.center, teacher.normal, teacher.size], dim=-1)  # (B, Q, 8)
    refiner = _RecordingRefiner(config.semi)
    train_step(state, inputs, config, refiner, PseudoLabelBank(), step_generator(0, 0))
    unlabelled = np.flatnonzero(~view.labelled.numpy())
    assert [r.scan_id for r in refiner.requests] == [view.scan_ids[b] for b in unlabelled]
    for b, request in zip(unlabelled, refiner.requests, strict=True):
        # which of the scene's teacher quads was submitted
        q = int(torch.argmin((quads[b] - torch.as_tensor(request.quad)).abs().sum(-1)))
        assert np.allclose(request.quad, quads[b, q].numpy(), atol=1e-6)
        assert q == int(torch.argmax(teacher.quadness[b]))


def test_gmf_without_normals_is_a_clear_error():
    config = tiny_config("gmf")
    state = build_train_state(config, "cpu")
    inputs = stream_for(config, *rooms()).batch_at(0)
    bare = replace(inputs.teacher_view, normals=None)
    with pytest.raises(ValueError, match="normals"):
        train_step(
            state,
            replace(inputs, teacher_view=bare),
            config,
            InProcessRefiner(config.semi),
            PseudoLabelBank(),
            step_generator(0, 0),
        )


def test_ddp_wrapped_student(tmp_path):
    dist = pytest.importorskip("torch.distributed")
    if not dist.is_available():
        pytest.skip("torch.distributed is not available")
    from torch.nn.parallel import DistributedDataParallel

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        torch.manual_seed(3)
        config = tiny_config("qmt")
        plain = build_train_state(config, "cpu")
        torch.manual_seed(3)
        wrapped = build_train_state(config, "cpu")
        wrapped.student = DistributedDataParallel(wrapped.student)
        inputs = stream_for(config, *rooms()).batch_at(0)
        torch.manual_seed(5)
        a = train_step(plain, inputs, config, None, None, step_generator(0, 0))
        torch.manual_seed(5)
        b = train_step(wrapped, inputs, config, None, None, step_generator(0, 0))
        assert a.loss == pytest.approx(b.loss, rel=1e-6)
        for t, s in zip(
            wrapped.teacher.parameters(), wrapped.student.module.parameters(), strict=True
        ):
            torch.testing.assert_close(t, s)  # EMA at step 0 copied the unwrapped student
        for p, q in zip(
            plain.student.parameters(), wrapped.student.module.parameters(), strict=True
        ):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    finally:
        dist.destroy_process_group()


def _two_rank_nan_step(rank: int, folder: str, results) -> None:
    """One rank of a gloo group of two: a step in which only rank 1's backward gives NaN."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    dist.init_process_group("gloo", init_method=f"file://{folder}/pg", rank=rank, world_size=2)
    try:
        torch.manual_seed(3)
        config = tiny_config("qmt")
        state = build_train_state(config, "cpu")
        state.student = DistributedDataParallel(state.student)
        stream = stream_for(config, *rooms(seed=rank))
        train_step(state, next(stream), config, None, None, step_generator(rank, 0))
        before = [p.detach().clone() for p in state.student.parameters()]
        if rank == 1:
            poisoned = next(p for p in state.student.parameters() if p.requires_grad)
            poisoned.register_hook(lambda grad: grad * float("nan"))
        metrics = train_step(state, next(stream), config, None, None, step_generator(rank, 1))
        unchanged = all(
            torch.equal(a, b) for a, b in zip(before, state.student.parameters(), strict=True)
        )
        results.put((rank, metrics.update_skipped, unchanged, state.step))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_under_ddp_a_nan_on_one_rank_skips_the_step_on_every_rank(tmp_path):
    # The averaged gradients carry one rank's NaN to all: every rank skips the same step, so
    # the replicas stay equal and none waits in a collective the others left.
    import torch.multiprocessing as mp

    context = mp.get_context("spawn")
    results = context.Queue()
    workers = [
        context.Process(target=_two_rank_nan_step, args=(rank, str(tmp_path), results))
        for rank in range(2)
    ]
    for worker in workers:
        worker.start()
    outcome = sorted(results.get(timeout=240) for _ in workers)
    for worker in workers:
        worker.join(timeout=60)
        assert worker.exitcode == 0
    assert outcome == [(0, True, True, 2), (1, True, True, 2)]


def test_collated_unlabelled_scans_have_no_walls():
    labelled, unlabelled = rooms()
    config = tiny_config("qmt")
    inputs = stream_for(config, labelled, unlabelled).batch_at(3)
    batch = inputs.student_view
    assert batch.labelled.tolist() == [True, True, False, False]
    assert not batch.wall_mask[2:].any()
    assert batch.points.shape == (4, 512, 3)
    assert inputs.teacher_view.scan_ids == batch.scan_ids
    assert not torch.equal(inputs.teacher_view.points, batch.points)  # another FPS seed
    # the same step gives the same batch (resume relies on it)
    again = stream_for(config, labelled, unlabelled).batch_at(3)
    assert torch.equal(again.student_view.points, batch.points)
    single = collate_scans([labelled[0]])
    assert single.labelled.tolist() == [True]
