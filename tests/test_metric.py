"""The layout metric: IoU against closed forms and scipy's half-space intersection, NMS,
matching, pooled F1, the predictions file and ``omnipq score``."""

from __future__ import annotations

import itertools
import json
from argparse import Namespace

import numpy as np
import pytest

from omnipq.config import EvalConfig
from omnipq.data.scan import Scan
from omnipq.data.store import write_scan
from omnipq.evaluation.metric import (
    corner_distance_matrix,
    evaluate_layouts,
    match_walls,
    match_walls_strict,
    postprocess_quads,
    precision_recall_f1,
)
from omnipq.evaluation.nms import (
    convex_intersection_area,
    convex_intersection_areas,
    nms_walls,
    wall_box_iou,
    wall_footprints,
)
from omnipq.evaluation.predictions import (
    PredictionsError,
    read_predictions,
    run_score,
    write_predictions,
)

CFG = EvalConfig()


def wall(cx, cy, cz=1.25, yaw=0.0, w=3.0, h=2.5, score=None):
    """A quad whose normal points at angle ``yaw`` in the xy plane."""
    row = [cx, cy, cz, np.cos(yaw), np.sin(yaw), 0.0, w, h]
    return np.array(row + ([] if score is None else [score]), dtype=np.float64)


# ---------------------------------------------------------------- IoU


def test_iou_axis_aligned_shift_closed_form():
    # Normal +x => tangent (0, -1): a shift along y slides the walls along their length.
    a, b = wall(0, 0, w=3.0, h=2.0), wall(0, 1.0, w=3.0, h=2.0, cz=1.5)
    inter = (3.0 - 1.0) * 0.1 * (2.25 - 0.5)  # z ranges [0.25, 2.25] and [0.5, 2.5]
    expected = inter / (2 * 3.0 * 0.1 * 2.0 - inter)
    np.testing.assert_allclose(wall_box_iou(a[None], b[None]), [[expected]], rtol=1e-12)


def test_iou_perpendicular_cross_closed_form():
    a, b = wall(0, 0, yaw=0.0, w=2.0, h=2.0), wall(0, 0, yaw=np.pi / 2, w=4.0, h=2.0)
    inter = 0.1 * 0.1 * 2.0
    expected = inter / (2.0 * 0.1 * 2.0 + 4.0 * 0.1 * 2.0 - inter)
    np.testing.assert_allclose(wall_box_iou(a[None], b[None])[0, 0], expected, rtol=1e-12)


def test_iou_identity_flip_and_disjoint():
    a = wall(1, 2, yaw=0.3)
    flipped = a.copy()
    flipped[3:5] *= -1  # the same box: the normal's sign does not change it
    far = wall(10, 2, yaw=0.3)
    above = wall(1, 2, cz=5.0, yaw=0.3)
    iou = wall_box_iou(a[None], np.stack([a, flipped, far, above]))
    np.testing.assert_allclose(iou, [[1.0, 1.0, 0.0, 0.0]], atol=1e-12)


def _scipy_iou(a, b, thickness):
    """Independent exact reference: the footprints' intersection from scipy's half-space
    intersection (interior point by linear programming), its area by ConvexHull, times the
    height overlap."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    def halfspaces(q):  # rows [A | b] with A p + b <= 0 inside the footprint
        n = np.array([q[3], q[4]]) / np.hypot(q[3], q[4])
        t = np.array([n[1], -n[0]])
        rows = []
        for axis, half in ((t, q[6] / 2), (n, thickness / 2)):
            for sign in (1.0, -1.0):
                rows.append([*(sign * axis), -sign * axis @ q[:2] - half])
        return np.array(rows)

    h = np.concatenate([halfspaces(a), halfspaces(b)])
    norms = np.linalg.norm(h[:, :2], axis=1)
    # Chebyshev centre: maximise r subject to A p + r |A_i| <= -b.
    lp = linprog(
        [0, 0, -1],
        A_ub=np.c_[h[:, :2], norms],
        b_ub=-h[:, 2],
        bounds=[(None, None)] * 2 + [(0, None)],
    )
    z_overlap = max(
        0.0, min(a[2] + a[7] / 2, b[2] + b[7] / 2) - max(a[2] - a[7] / 2, b[2] - b[7] / 2)
    )
    if lp.x[2] <= 1e-12 or z_overlap == 0:
        return 0.0
    corners = HalfspaceIntersection(h, lp.x[:2]).intersections
    inter = ConvexHull(corners).volume * z_overlap
    va, vb = a[6] * thickness * a[7], b[6] * thickness * b[7]
    return inter / (va + vb - inter)


@pytest.mark.parametrize("thickness", [0.1, 0.8])
def test_iou_rotated_matches_scipy_half_space_intersection(thickness):
    rng = np.random.default_rng(7)
    for _ in range(20):
        a = wall(0, 0, yaw=rng.uniform(0, 2 * np.pi), w=rng.uniform(1, 3), h=2.0)
        b = wall(
            *rng.uniform(-0.3 * thickness, 0.3 * thickness, size=2),
            cz=1.25 + rng.uniform(-0.5, 0.5),
            yaw=np.arctan2(a[4], a[3]) + rng.uniform(-0.4, 0.4),
            w=rng.uniform(1, 3),
            h=rng.uniform(1.5, 2.5),
        )
        exact = wall_box_iou(a[None], b[None], thickness)[0, 0]
        assert exact > 0.01
        np.testing.assert_allclose(exact, _scipy_iou(a, b, thickness), rtol=1e-9)
        # Symmetric.
        np.testing.assert_allclose(exact, wall_box_iou(b[None], a[None], thickness)[0, 0])


def test_batched_intersection_matches_scalar_clipping():
    rng = np.random.default_rng(5)
    num = 300
    a = np.stack([wall(0, 0, yaw=rng.uniform(0, 6.3), w=rng.uniform(0.5, 3)) for _ in range(num)])
    b = np.stack(
        [
            wall(*rng.uniform(-1, 1, 2), yaw=rng.uniform(0, 6.3), w=rng.uniform(0.5, 3))
            for _ in range(num)
        ]
    )
    b[:20] = a[:20]  # identical
    b[20:40, 3:5] = a[20:40, 3:5]  # parallel, shifted: collinear edges
    b[20:40, :2] = a[20:40, :2] + 0.3 * a[20:40, 3:5] * rng.uniform(-1, 1, (20, 1))
    b[40:60] = a[40:60]
    b[40:60, 6] *= 0.5  # contained along the length
    for thickness in (0.1, 1.0):
        fa, fb = wall_footprints(a, thickness), wall_footprints(b, thickness)
        reference = np.array([convex_intersection_area(p, q) for p, q in zip(fa, fb, strict=True)])
        np.testing.assert_allclose(convex_intersection_areas(fa, fb), reference, atol=1e-10)


# ---------------------------------------------------------------- NMS


def test_nms_suppresses_overlapping_lower_score_keeps_distant():
    quads = np.stack(
        [
            wall(0, 0.05, score=0.7),  # near-duplicate of the next, lower score
            wall(0, 0, score=0.9),
            wall(5, 5, yaw=1.0, score=0.6),  # far away
        ]
    )
    np.testing.assert_array_equal(nms_walls(quads, 0.25), [1, 2])


def test_nms_threshold_on_closed_form_iou():
    # Sliding along the length by d gives IoU (w - d) / (w + d) (same h, cz).
    w = 3.0
    d_keep = w * (1 - 0.2) / (1 + 0.2)  # IoU 0.2 <= 0.25: both kept
    d_drop = w * (1 - 0.3) / (1 + 0.3)  # IoU 0.3 > 0.25: suppressed
    for d, kept in ((d_keep, 2), (d_drop, 1)):
        quads = np.stack([wall(0, 0, w=w, score=0.9), wall(0, d, w=w, score=0.8)])
        assert len(nms_walls(quads, 0.25)) == kept


def test_postprocess_equals_nms_then_threshold():
    rng = np.random.default_rng(3)
    for _ in range(5):
        quads = np.stack(
            [
                wall(*rng.uniform(-1, 1, 2), yaw=rng.choice([0, np.pi / 2]), score=rng.uniform())
                for _ in range(40)
            ]
        )
        kept = quads[nms_walls(quads, CFG.nms_iou, CFG.wall_thickness)]
        reference = kept[kept[:, 8] > CFG.score_threshold]
        np.testing.assert_array_equal(postprocess_quads(quads, CFG), reference)


# ---------------------------------------------------------------- matching


def _reference_corners(q):
    """Corners straight from the protocol text, float64: c +- (w/2) t +- (h/2) z."""
    n = np.array([q[3], q[4], 0.0]) / np.hypot(q[3], q[4])
    t = np.array([n[1], -n[0], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    c = q[:3]
    return np.array(
        [
            c - q[6] / 2 * t - q[7] / 2 * z,
            c + q[6] / 2 * t - q[7] / 2 * z,
            c + q[6] / 2 * t + q[7] / 2 * z,
            c - q[6] / 2 * t + q[7] / 2 * z,
        ]
    )


def test_corner_distance_matches_reference_loop():
    rng = np.random.default_rng(0)
    pred = np.stack([wall(*rng.normal(size=2), yaw=rng.uniform(0, 6.3)) for _ in range(5)])
    gt = np.stack([wall(*rng.normal(size=2), yaw=rng.uniform(0, 6.3)) for _ in range(4)])
    expected = np.empty((5, 4))
    for i, j in itertools.product(range(5), range(4)):
        pc, gc = _reference_corners(pred[i]), _reference_corners(gt[j])
        direct = np.linalg.norm(pc - gc, axis=1).max()
        mirrored = np.linalg.norm(pc - gc[[1, 0, 3, 2]], axis=1).max()
        expected[i, j] = min(direct, mirrored)
    np.testing.assert_allclose(corner_distance_matrix(pred, gt), expected, rtol=1e-12)


@pytest.mark.parametrize(
    "direction", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.6, 0.8, 0), (0.48, 0.6, 0.64)]
)
def test_shift_039_hits_041_misses(direction):
    gt = wall(1, 2, yaw=0.7)[None]
    unit = np.asarray(direction, dtype=np.float64)
    for distance, hit in ((0.39, True), (0.41, False)):
        pred = gt.copy()
        pred[0, :3] += distance * unit
        assert match_walls(pred, gt, 0.4).tolist() == [hit]


def test_size_change_moves_each_corner_half():
    gt = wall(0, 0, w=3.0, h=2.5)[None]
    for delta, hit in ((0.78, True), (0.82, False)):
        for column in (6, 7):
            pred = gt.copy()
            pred[0, column] += delta  # each corner moves by delta / 2
            assert match_walls(pred, gt, 0.4).tolist() == [hit]


def test_mirrored_normal_accepted():
    gt = wall(0, 0, yaw=0.4, w=3.0)[None]
    pred = gt.copy()
    pred[0, 3:5] *= -1
    # The direct order alone would be 3 m off (corners swap along the wall).
    direct = np.linalg.norm(_reference_corners(pred[0]) - _reference_corners(gt[0]), axis=1).max()
    assert direct == pytest.approx(3.0)
    assert match_walls(pred, gt, 0.4).tolist() == [True]
    assert match_walls_strict(pred, gt, 0.4).tolist() == [True]


def test_a_tilted_or_unnormalised_predicted_normal_is_read_as_its_horizontal_direction():
    # `omnipq score` reads normals from any file: (0.6 cos, 0.6 sin, 0.8) and twice the unit
    # normal both name the wall of the horizontal unit normal (cos, sin, 0).
    rng = np.random.default_rng(3)
    gt = np.stack([wall(*rng.normal(size=2), yaw=rng.uniform(0, 6.3)) for _ in range(4)])
    pred = np.stack([wall(*rng.normal(size=2), yaw=rng.uniform(0, 6.3)) for _ in range(5)])
    unit = corner_distance_matrix(pred, gt)
    for scale, tilt in ((0.6, 0.8), (2.0, 0.0), (0.01, -3.0)):
        odd = pred.copy()
        odd[:, 3:5] *= scale
        odd[:, 5] = tilt
        np.testing.assert_allclose(corner_distance_matrix(odd, gt), unit, rtol=1e-12)
    np.testing.assert_allclose(np.diag(corner_distance_matrix(gt, gt)), 0.0, atol=1e-12)


def test_duplicates_count_standard_not_strict():
    gt = wall(0, 0)[None]
    pred = np.stack([wall(0, 0), wall(0.05, 0), wall(4, 4)])
    assert match_walls(pred, gt, 0.4).tolist() == [True, True, False]
    assert match_walls_strict(pred, gt, 0.4).sum() == 1


def test_strict_is_maximum_matching_brute_force():
    rng = np.random.default_rng(11)
    for _ in range(30):
        gt = np.stack([wall(rng.uniform(0, 1.0), 0) for _ in range(rng.integers(1, 4))])
        pred = np.stack([wall(rng.uniform(0, 1.0), 0) for _ in range(rng.integers(1, 5))])
        ok = corner_distance_matrix(pred, gt) <= 0.4
        # Every injective map from the smaller side into the larger one.
        small, large = sorted((ok, ok.T), key=lambda m: m.shape[0])
        best = max(
            sum(small[i, j] for i, j in enumerate(perm))
            for perm in itertools.permutations(range(large.shape[0]), small.shape[0])
        )
        strict = match_walls_strict(pred, gt, 0.4)
        assert strict.sum() == best
        assert (strict <= match_walls(pred, gt, 0.4)).all()


def test_strict_beats_greedy_case():
    # pred 0 is close to both GT walls, pred 1 only to GT 0: the only 2-matching is 0->1, 1->0.
    gt = np.stack([wall(0.0, 0), wall(0.5, 0)])
    pred = np.stack([wall(0.25, 0), wall(-0.3, 0)])
    assert match_walls_strict(pred, gt, 0.4).tolist() == [True, True]


# ---------------------------------------------------------------- pooled F1


def test_perfect_predictions_score_one():
    gt = {"a": np.stack([wall(0, 0), wall(3, 3, yaw=np.pi / 2)]), "b": wall(1, 1)[None]}
    pred = {k: np.concatenate([v, np.ones((len(v), 1))], axis=1) for k, v in gt.items()}
    r = evaluate_layouts(pred, gt, CFG)
    assert (r.precision, r.recall, r.f1) == (1.0, 1.0, 1.0)
    assert (r.strict_precision, r.strict_recall, r.strict_f1) == (1.0, 1.0, 1.0)
    assert (r.num_pred, r.num_gt, r.tp, r.num_scans) == (3, 3, 3, 2)


def test_pooled_counts_two_scenes_by_hand():
    gt = {
        "s1": np.stack([wall(0, 0), wall(10, 0)]),
        "s2": np.stack([wall(0, 0), wall(0, 10), wall(10, 10, yaw=1.0)]),
        "s3": wall(0, 0)[None],  # no predictions at all: 1 more GT, nothing else
        "s4": np.zeros((0, 8)),  # a labelled scan without walls: its predictions are all FPs
    }
    pred = {
        # TP on wall 0, a duplicate 0.3 m away along the normal (thin boxes do not overlap,
        # so NMS keeps it: TP standard, not strict), a FP, and a low score quad that is dropped.
        "s1": np.stack(
            [
                wall(0, 0, score=0.9),
                wall(0.3, 0, score=0.8),
                wall(5, 5, score=0.7),
                wall(10, 0, score=0.4),
            ]
        ),
        "s2": np.stack([wall(0, 10.2, score=0.95)]),
        "s4": np.stack([wall(0, 0, score=0.9), wall(0, 5, score=0.2)]),  # 1 kept, 1 dropped
    }
    r = evaluate_layouts(pred, gt, CFG)
    assert (r.num_pred, r.num_gt, r.tp, r.strict_tp, r.num_scans) == (5, 6, 3, 2, 4)
    assert r.precision == pytest.approx(3 / 5) and r.recall == pytest.approx(3 / 6)
    assert r.f1 == pytest.approx(2 * 0.6 * 0.5 / 1.1)
    assert r.strict_precision == pytest.approx(2 / 5) and r.strict_recall == pytest.approx(2 / 6)
    assert r.strict_f1 == pytest.approx(2 * 0.4 * (1 / 3) / (0.4 + 1 / 3))


def test_zero_safe_and_unknown_scan():
    assert precision_recall_f1(0, 0, 0) == (0.0, 0.0, 0.0)
    assert precision_recall_f1(0, 5, 0) == (0.0, 0.0, 0.0)
    r = evaluate_layouts({}, {"a": wall(0, 0)[None]}, CFG)
    assert (r.f1, r.num_pred, r.num_gt) == (0.0, 0, 1)
    with pytest.raises(ValueError, match="ghost"):
        evaluate_layouts({"ghost": wall(0, 0, score=1)[None]}, {"a": wall(0, 0)[None]}, CFG)


# ---------------------------------------------------------------- predictions file and score


def test_predictions_round_trip(tmp_path):
    preds = {"b": np.stack([wall(0, 0, score=0.9), wall(1, 2, score=0.3)]), "a": np.zeros((0, 9))}
    path = write_predictions(str(tmp_path / "out" / "p.json"), preds)
    back = read_predictions(path)
    assert sorted(back) == ["a", "b"]
    np.testing.assert_array_equal(back["b"], preds["b"])
    assert back["a"].shape == (0, 9)


@pytest.mark.parametrize(
    "content, problem",
    [
        ("{not json", "not valid JSON"),
        ('{"walls": []}', '{"scans"'),
        ('{"scans": [{"walls": []}]}', "scan_id"),
        ('{"scans": [{"scan_id": "a", "walls": [[1,2,3,4,5,6,7,8]]}]}', "9 numbers"),
        ('{"scans": [{"scan_id": "a", "walls": [[1,2,3,4,5,6,7,8,NaN]]}]}', "NaN"),
        ('{"scans": [{"scan_id": "a", "walls": [[1,2,3,1,0,0,-2,2,0.9]]}]}', "w=-2, h=2"),
        ('{"scans": [{"scan_id": "a", "walls": [[1,2,3,1,0,0,2,-0.5,0.9]]}]}', "must be >= 0"),
        ('{"scans": [{"scan_id": "a", "walls": []}, {"scan_id": "a", "walls": []}]}', "twice"),
    ],
)
def test_bad_predictions_file_names_file(tmp_path, content, problem):
    path = tmp_path / "broken_preds.json"
    path.write_text(content)
    with pytest.raises(PredictionsError) as info:
        read_predictions(str(path))
    assert "broken_preds.json" in str(info.value) and problem in str(info.value)


def _labelled_folder(tmp_path):
    points = np.random.default_rng(0).uniform(0, 3, size=(50, 3)).astype(np.float32)
    gt = {"r1": np.stack([wall(0, 0), wall(10, 0)]), "r2": wall(0, 0)[None]}
    for scan_id, walls in gt.items():
        write_scan(Scan(scan_id, points, walls=walls.astype(np.float32)), str(tmp_path / "data"))
    write_scan(Scan("unlabelled", points), str(tmp_path / "data"))
    return str(tmp_path / "data")


def test_run_score_prints_one_json(tmp_path, capsys):
    data = _labelled_folder(tmp_path)
    preds = {"r1": np.stack([wall(0, 0.1, score=0.9), wall(4, 4, score=0.8)])}  # r2: none
    path = write_predictions(str(tmp_path / "p.json"), preds)
    assert run_score(Namespace(predictions=path, data=data)) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["num_pred"], out["num_gt"], out["tp"]) == (2, 3, 1)
    assert out["precision"] == pytest.approx(0.5) and out["recall"] == pytest.approx(1 / 3)
    assert out["f1"] == pytest.approx(0.4) and "strict_f1" in out
    assert out["num_without_predictions"] == 1  # r2, scored as no walls
    # A stricter score threshold from the command line drops the 0.8 FP.
    run_score(Namespace(predictions=path, data=data, score_threshold=0.85, nms_iou=None))
    assert json.loads(capsys.readouterr().out)["num_pred"] == 1
    # Predictions for the folder's unlabelled scan are skipped and counted, not scored.
    preds["unlabelled"] = np.stack([wall(1, 1, score=0.9)] * 3)
    path = write_predictions(str(tmp_path / "p2.json"), preds)
    run_score(Namespace(predictions=path, data=data))
    out = json.loads(capsys.readouterr().out)
    assert (out["num_pred"], out["tp"], out["num_unlabelled_skipped"]) == (2, 1, 1)


def test_run_score_unknown_scan_is_error(tmp_path):
    data = _labelled_folder(tmp_path)
    path = write_predictions(str(tmp_path / "p.json"), {"elsewhere": wall(0, 0, score=1)[None]})
    with pytest.raises(PredictionsError, match="elsewhere"):
        run_score(Namespace(predictions=path, data=data))
