"""The evaluation's view seed (``evaluate_model(view_seed=...)``) and benchmarks/view_f1.py,
which scores a cell on several FPS views and pairs cells by seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from test_equivariance_diagnostic import scored_setup  # noqa: E402

from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import sample_scan
from omnipq.evaluation.metric import evaluate_layouts
from omnipq.training.predict import PREDICT_SEED, evaluate_model

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def view_f1(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import view_f1

    return view_f1


def test_the_view_seed_is_the_fps_seed_of_the_scored_sample():
    """Scored against predictions made here on each room's sample with that FPS seed; the
    default is the protocol's seed, and another seed is another sample with another score."""
    model, config, scans = scored_setup()
    results = {}
    for seed in (PREDICT_SEED, 1):
        views = [sample_scan(s, config.model.num_points, seed) for s in scans]
        with torch.no_grad():
            quads = model(collate_scans(views).points).final.as_quads().numpy()
        reference = evaluate_layouts(
            {s.scan_id: q for s, q in zip(scans, quads, strict=True)},
            {s.scan_id: s.walls for s in scans},
            config.eval,
        )
        results[seed] = evaluate_model(model, scans, config.model, config.eval, view_seed=seed)
        assert results[seed].as_dict() == pytest.approx(reference.as_dict())
    default = evaluate_model(model, scans, config.model, config.eval)
    assert default.as_dict() == results[PREDICT_SEED].as_dict()
    assert results[1].as_dict() != results[PREDICT_SEED].as_dict()


def test_cells_pair_by_seed_within_their_grid_and_weights(view_f1):
    key, seed = view_f1.cell_key(Path("results/joint/cells/semi-qmt_gmf-p0.1-s12"), "teacher")
    assert (key, seed) == ("joint/semi-qmt_gmf-p0.1:teacher", 12)
    with pytest.raises(ValueError, match="not a cell folder name"):
        view_f1.cell_key(Path("results/joint/cells/pretrain"), "student")
    scored = [
        view_f1.Scored("g/base:student", 0, (10.0, 14.0)),
        view_f1.Scored("g/base:student", 1, (20.0, 20.0)),
        view_f1.Scored("g/m:teacher", 0, (15.0, 13.0)),
        view_f1.Scored("g/m:teacher", 1, (18.0, 24.0)),
        view_f1.Scored("g/m:teacher", 2, (30.0, 30.0)),  # no reference on seed 2: unpaired
    ]
    assert view_f1.paired(scored, "g/base:student") == {
        "g/m:teacher": {0: (5.0, 2.0), 1: (-2.0, 1.0)}
    }
    assert view_f1.mean_and_spread([5.0, -2.0]) == "+1.5 (s.d. 4.9)"
    with pytest.raises(ValueError, match="no cell scored as the reference"):
        view_f1.paired(scored, "g/other:student")


def test_a_recorded_cell_is_its_runs_protocol_scores_and_pairs_on_view_0_only(view_f1, tmp_path):
    cell = tmp_path / "joint" / "cells" / "semi-qmt_gmf-p0.1-s6"
    cell.mkdir(parents=True)
    summary = {"eval_weights": "teacher", "final_eval": {"f1": 0.25, "tp": 3}}
    (cell / "result.json").write_text(json.dumps({"summary": summary}))
    (cell / "student_eval.json").write_text(json.dumps({"f1": 0.2462, "tp": 2}))
    recorded = view_f1.recorded_scores(cell)
    assert recorded == [
        view_f1.Scored("joint/semi-qmt_gmf-p0.1:teacher", 6, (25.0,)),
        view_f1.Scored("joint/semi-qmt_gmf-p0.1:student", 6, (pytest.approx(24.62),)),
    ]
    base = view_f1.Scored("joint/base:student", 6, (29.0, 27.0))
    (difference,) = view_f1.paired([base, recorded[0]], "joint/base:student").values()
    assert difference[6][0] == -4.0 and math.isnan(difference[6][1])
    assert view_f1.mean_and_spread([float("nan"), 2.0]) == "+2.0"
    assert view_f1.mean_and_spread([float("nan")]) == "n/a"


def test_saved_scores_load_back_equal(view_f1, tmp_path):
    scored = [
        view_f1.Scored("g/base:student", 3, (10.25, 14.5)),
        view_f1.Scored("g/m:t", 0, (1.0,)),
    ]
    view_f1.save_scores(tmp_path / "scores.json", scored)
    assert view_f1.load_scores(tmp_path / "scores.json") == scored
