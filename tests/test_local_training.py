"""The local loop: data split, exact resume, overfitting, no Ray, predict/eval."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

# The tiny model and the box rooms are shared with the train-step tests (same folder,
# importable under pytest's default rootdir-based import mode).
from test_train_step import box_room, tiny_config  # noqa: E402

from omnipq.config import EvalConfig, JobConfig, config_to_dict, load_config, parse_overrides
from omnipq.data.store import read_folder, write_scan
from omnipq.evaluation.predictions import read_predictions, score_predictions
from omnipq.semi.refiner import BANK_CHECKPOINT_KEY
from omnipq.training.checkpoint import load_model_for_inference
from omnipq.training.data import (
    StepInputStream,
    load_local_data,
    presample,
    split_labelled,
    validation_scans,
)
from omnipq.training.local import train_local
from omnipq.training.predict import evaluate_model, predict_scan, run_eval, run_predict
from omnipq.viz import _predict_with_checkpoint


def write_rooms(
    folder: Path, num: int, seed: int, labelled: bool = True, prefix: str = "room"
) -> list[str]:
    rng = np.random.default_rng(seed)
    ids = []
    for i in range(num):
        scan = box_room(rng, f"{prefix}{i:02d}", labelled=labelled)
        write_scan(scan, str(folder))
        ids.append(scan.scan_id)
    return ids


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("data")
    write_rooms(root / "train", 4, seed=10)
    write_rooms(root / "val", 2, seed=11, prefix="val")
    (root / "train" / "broken.npz").write_bytes(b"not an npz")
    return {"train": root / "train", "val": root / "val", "root": root}


def job(dataset, tmp_path: Path, method: str = "qmt", **train) -> JobConfig:
    config = tiny_config(method)
    data = replace(
        config.data, train=str(dataset["train"]), val=str(dataset["val"]), labelled_fraction=0.5
    )
    values = dict(num_steps=6, batch_size=2, eval_every=0, checkpoint_every=3, log_every=1, seed=0)
    values.update(train)
    return replace(
        config,
        data=data,
        run=replace(config.run, name="run", out_dir=str(tmp_path)),
        train=replace(config.train, **values),
    )


def test_split_takes_the_first_sorted_ids(dataset):
    scans = read_folder(str(dataset["train"])).scans
    labelled, rest = split_labelled(list(reversed(scans)), 0.5)
    assert [s.scan_id for s in labelled] == ["room00", "room01"]
    assert [s.scan_id for s in rest] == ["room02", "room03"]


def test_local_data_strips_walls_and_counts_bad_files(dataset, tmp_path):
    data = load_local_data(job(dataset, tmp_path, "qmt"))
    assert [s.scan_id for s in data.labelled] == ["room00", "room01"]
    assert [s.scan_id for s in data.unlabelled] == ["room02", "room03"]
    assert all(s.walls is None for s in data.unlabelled)  # the files had walls
    assert data.num_bad_files == 1 and "broken.npz" in data.bad_files[0][0]
    supervised = load_local_data(job(dataset, tmp_path, "supervised"))
    assert supervised.unlabelled == ()


def test_a_val_folder_with_nothing_to_score_fails_before_training(dataset, tmp_path):
    # Every val file bad, or none labelled: the local mode and the Ray driver's evaluation
    # both refuse it by name rather than report a run without a score.
    from omnipq.distributed.trainer import evaluate_checkpoint

    val = tmp_path / "val"
    (val / "a.npz").parent.mkdir()
    (val / "a.npz").write_bytes(b"not an npz")
    write_rooms(val, 1, seed=12, labelled=False, prefix="bare")
    config = job(dataset, tmp_path, "qmt")
    config = replace(config, data=replace(config.data, val=str(val)))
    expected = f"{val}: no labelled scan to validate on (1 bad files, 1 scans without walls)"
    with pytest.raises(ValueError, match="first bad file .*a.npz") as raised:
        load_local_data(config)
    assert str(raised.value).startswith(expected)
    with pytest.raises(ValueError, match="no labelled scan to validate on"):
        evaluate_checkpoint(config, checkpoint=None)


def test_fully_labelled_split_feeds_the_teacher_its_labelled_scans(dataset, tmp_path):
    # The paper's 100 % row: D_U is empty, so QMT and GMF read the labelled scans, whose
    # walls still supervise the student but never reach the teacher terms.
    config = job(dataset, tmp_path, "qmt_gmf")
    data = load_local_data(replace(config, data=replace(config.data, labelled_fraction=1.0)))
    ids = ["room00", "room01", "room02", "room03"]
    assert [s.scan_id for s in data.labelled] == ids
    assert [s.scan_id for s in data.unlabelled] == ids
    assert all(s.walls is not None for s in data.labelled)
    assert all(s.walls is None and s.normals is not None for s in data.unlabelled)


def test_gmf_runs_on_scans_stored_without_normals(tmp_path):
    # Real scans converted without --normals: the loader estimates the unlabelled scans'
    # normals (GMF reads them) and leaves the labelled scans without; the step's batches
    # must keep the estimated ones rather than drop the whole batch's to None.
    rng = np.random.default_rng(3)
    for i in range(4):
        write_scan(replace(box_room(rng, f"room{i:02d}"), normals=None), str(tmp_path / "train"))
    config = job({"train": tmp_path / "train", "val": tmp_path / "train"}, tmp_path, "gmf")
    config = replace(config, train=replace(config.train, num_steps=2, checkpoint_every=0))
    data = load_local_data(config)
    assert all(s.normals is None for s in data.labelled)
    expected = {s.scan_id: s for s in data.unlabelled}
    assert all(s.normals is not None for s in expected.values())

    stream = StepInputStream.from_config(data, config, prefetch=False)
    teacher = stream.batch_at(0).teacher_view
    assert teacher.normals is not None
    for row, scan_id in enumerate(teacher.scan_ids):
        normals = teacher.normals[row].numpy()
        if teacher.labelled[row]:
            assert not normals.any()
            continue
        # Each teacher point's normal is the estimated normal of that point of the scan.
        scan = expected[scan_id]
        index = {tuple(p): k for k, p in enumerate(scan.points)}
        rows = [index[tuple(p)] for p in teacher.points[row].numpy()]
        np.testing.assert_array_equal(normals, scan.normals[rows])
    assert not teacher.labelled.all() and teacher.labelled.any()

    summary = train_local(config, resume=False, progress=False)
    assert summary["steps"] == 2
    lines = [json.loads(x) for x in (config.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert sum(x.get("pseudo_labels_requested", 0) for x in lines if x["kind"] == "train") > 0


def test_parse_overrides_reads_toml_literals():
    got = parse_overrides(
        [
            "train.num_steps=50",
            "run.name=demo",
            "semi.qmt_plain=true",
            "optim.lr=1e-3",
            'data.train="a b"',
        ]
    )
    assert got == {
        "train": {"num_steps": 50},
        "run": {"name": "demo"},
        "semi": {"qmt_plain": True},
        "optim": {"lr": 1e-3},
        "data": {"train": "a b"},
    }


def resume_job(dataset, tmp_path: Path, method: str) -> JobConfig:
    """``job`` with an eval every 2 steps and every teacher quad eligible for a GMF refit (the
    tiny model's scores are low). ``qmt_gmf_scheduled``: QMT + GMF in asynchronous mode,
    each refit handed to the bank one step after its request (semi.gmf_delivery_lag), one
    of the two unlabelled rooms a step: a room's label dates from its visit two steps back."""
    scheduled = method == "qmt_gmf_scheduled"
    config = job(dataset, tmp_path, "qmt_gmf" if scheduled else method, eval_every=2)
    semi = replace(config.semi, gmf_min_score=0.0)
    if scheduled:
        # Batches of three scans on the machine's threads: the batch that made advanced
        # indexing's backward (the former gather_points) round by thread timing.
        semi = replace(semi, gmf_async=True, gmf_delivery_lag=1, unlabelled_per_batch=1)
    return replace(config, semi=semi)


# The log keys that hold wall times: the only ones two runs of one job may differ in.
TIMING_KEYS = {"step_seconds", "data_seconds", "seconds"}


def read_lines(config: JobConfig) -> list[dict]:
    return [json.loads(x) for x in (config.run_dir / "metrics.jsonl").read_text().splitlines()]


def test_predict_reads_a_folder_past_its_bad_files_and_names_them(dataset, tmp_path):
    from omnipq.training.predict import read_input_scans

    folder = tmp_path / "scans"
    folder.mkdir()
    good = sorted(dataset["val"].glob("*.npz"))[0]
    (folder / good.name).write_bytes(good.read_bytes())
    (folder / "cut.npz").write_bytes(good.read_bytes()[:100])
    (folder / "noise.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 9\n")
    scans, bad = read_input_scans(str(folder))
    assert [s.scan_id for s in scans] == [good.stem]
    assert sorted(Path(path).name for path, _ in bad) == ["cut.npz", "noise.ply"]
    assert all(problem for _, problem in bad)


def test_a_fresh_run_over_a_run_with_a_checkpoint_is_refused(dataset, tmp_path):
    from omnipq.cli import build_parser
    from omnipq.training.local import RunExistsError

    config = job(dataset, tmp_path, "supervised")
    config.run_dir.mkdir(parents=True)
    (config.run_dir / "checkpoint.pt").write_bytes(b"a long run's weights")
    (config.run_dir / "metrics.jsonl").write_text('{"kind": "train", "step": 0}\n')
    with pytest.raises(RunExistsError, match="--resume to continue it, --overwrite"):
        train_local(config, resume=False, progress=False)
    # Nothing of the run was touched.
    assert (config.run_dir / "checkpoint.pt").read_bytes() == b"a long run's weights"
    assert (config.run_dir / "metrics.jsonl").read_text() == '{"kind": "train", "step": 0}\n'
    parser = build_parser()
    assert parser.parse_args(["train", "--config", "x.toml", "--overwrite"]).overwrite
    with pytest.raises(SystemExit):  # one or the other
        parser.parse_args(["train", "--config", "x.toml", "--overwrite", "--resume"])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["qmt", "qmt_gmf", "qmt_gmf_scheduled"])
def test_resume_is_an_exact_continuation(dataset, tmp_path, method, caplog):
    # eval_every=2 puts an eval line at the checkpoint's step and one after it.
    straight = resume_job(dataset, tmp_path / "a", method)
    summary = train_local(straight, resume=False, progress=False)
    assert summary["steps"] == 6 and summary["num_bad_files"] == 1
    if method != "qmt":  # the refits draw random quantiles: they must be used here
        assert summary["pseudo_labels"]["accepted"] > 0
    if method == "qmt_gmf_scheduled":
        # Step 3 uses the bank's label of step 1, step 4 the refit of step 2 that the
        # step-3 checkpoint holds in flight: the resume needs both back.
        after = [x for x in read_lines(straight) if x["kind"] == "train" and x["step"] >= 3]
        assert any(x["gmf"] > 0 for x in after)

    # A crash between checkpoints: the run got to step 5, its last checkpoint is step 3's.
    split = resume_job(dataset, tmp_path / "b", method)
    first = train_local(split, resume=False, progress=False, max_steps_this_run=3)
    assert first["steps"] == 3 and not first["finished"]
    kept = (split.run_dir / "checkpoint.pt").read_bytes()
    train_local(split, resume=True, progress=False, max_steps_this_run=2)
    (split.run_dir / "checkpoint.pt").write_bytes(kept)
    with open(split.run_dir / "metrics.jsonl", "a") as log_file:  # the crash cut a line short
        log_file.write('{"kind": "train", "st')
    if method == "qmt_gmf":
        # A synchronous step reads only its own refits: a checkpoint without the bank (as
        # written before banks were kept) resumes exactly all the same, without a warning.
        payload = torch.load(split.run_dir / "checkpoint.pt", weights_only=True)
        del payload["extra"][BANK_CHECKPOINT_KEY]
        torch.save(payload, split.run_dir / "checkpoint.pt")
    caplog.clear()
    second = train_local(split, resume=True, progress=False)
    assert not [r for r in caplog.records if "holds no" in r.getMessage()]
    assert any(
        "metrics.jsonl: line" in r.getMessage() and "not JSON" in r.getMessage()
        for r in caplog.records
    )
    assert second["resumed_from"] == 3 and second["steps"] == 6

    # The log of the resumed run is the uninterrupted run's: no step twice, none missing.
    assert [{k: v for k, v in x.items() if k not in TIMING_KEYS} for x in read_lines(split)] == [
        {k: v for k, v in x.items() if k not in TIMING_KEYS} for x in read_lines(straight)
    ]

    def final(config):
        payload = torch.load(config.run_dir / "checkpoint.pt", weights_only=True)
        return payload["student"], payload["teacher"]

    for a, b in zip(final(straight), final(split), strict=True):
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)

    assert summary["final_eval"] == second["final_eval"]


def test_the_resumed_log_keeps_whole_lines_only(tmp_path, caplog):
    from omnipq.training.local import _drop_lines_after

    path = tmp_path / "metrics.jsonl"
    train = [json.dumps({"kind": "train", "step": s}) for s in range(3)]
    # A whole record without its newline (the crash came between the two writes): kept,
    # and ended, so that the resumed run's next line does not join it.
    path.write_text("\n".join(train))
    assert _drop_lines_after(path, 3) == 0
    assert path.read_text() == "".join(x + "\n" for x in train)
    # A record cut short: dropped, with a warning naming the file and the line.
    path.write_text("".join(x + "\n" for x in train) + '{"kind": "tr')
    with caplog.at_level("WARNING", logger="omnipq.training.local"):
        assert _drop_lines_after(path, 2) == 2  # step 2's line (past the checkpoint), the cut one
    assert path.read_text() == "".join(x + "\n" for x in train[:2])
    assert f"{path}: line 4 is not JSON" in caplog.text


@pytest.mark.slow
def test_local_loop_trains_the_geometry_and_predicts_as_it_evaluates(dataset, tmp_path, capsys):
    config = job(dataset, tmp_path, "supervised", num_steps=60, checkpoint_every=0, eval_every=30)
    config = replace(
        config,
        optim=replace(config.optim, lr=5e-3, decoder_lr=5e-3, grad_clip=1.0),
        # The CPU jobs' targets: every seed on a wall rectangle is a positive. Under the
        # reference's centre rule the tiny model's proposals leave the walls' centres after
        # its first step, so no proposal is positive and only the score term trains.
        loss=replace(config.loss, assignment="surface", positive_radius=0.2, negative_radius=0.4),
        # Presampled below the rooms' 1024 points (and above the model's 512): predict and
        # eval must both see the view the training validated on.
        data=replace(
            config.data, augment=replace(config.data.augment, rotate=False), presample_points=800
        ),
    )
    summary = train_local(config, resume=False, progress=False)
    lines = [json.loads(x) for x in (config.run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in lines if x["kind"] == "train"]
    assert len(losses) == 60
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.6 * first, (first, last)
    # The geometry trains, not only the score: every step has positive proposals (the
    # centre, normal and size terms are never 0), and the size term falls on its own. In 60
    # steps the centre and normal terms do not yet fall (1.6 and 0.95 at both ends).
    train_lines = [x for x in lines if x["kind"] == "train"]
    for term in ("center", "normal", "size"):
        assert min(x[term] for x in train_lines) > 0, term
    sizes = [x["size"] for x in train_lines]
    assert np.mean(sizes[-5:]) < 0.6 * np.mean(sizes[:5]), (sizes[:5], sizes[-5:])
    assert any(x["kind"] == "eval" and x["step"] == 30 for x in lines)
    written = json.loads((config.run_dir / "metrics.json").read_text())
    for key in ("precision", "recall", "f1", "strict_f1"):
        assert 0.0 <= written["final_eval"][key] <= 1.0
    assert written["method"] == "supervised" and written["scans_per_second"] > 0
    assert summary["num_labelled"] == 2

    # predict + score of the written file == eval, through independent code paths
    checkpoint = config.run_dir / "checkpoint.pt"
    model, loaded = load_model_for_inference(checkpoint)
    val = read_folder(str(dataset["val"])).scans
    direct = evaluate_model(model, validation_scans(val, loaded.data), loaded.model, loaded.eval)
    out = tmp_path / "pred.json"
    run_predict(
        argparse.Namespace(
            checkpoint=str(checkpoint),
            input=str(dataset["val"]),
            output=str(out),
            score_threshold=None,
            nms_iou=None,
        )
    )
    predictions = read_predictions(str(out))
    assert set(predictions) == {"val00", "val01"}
    for scan in val:
        kept = predict_scan(model, presample(scan, 800), loaded.model, loaded.eval)
        assert kept.shape[1] == 9 and (kept[:, 8] > loaded.eval.score_threshold).all()
        np.testing.assert_allclose(predictions[scan.scan_id], kept, rtol=1e-6, atol=1e-6)
        # omnipq viz --checkpoint draws the same walls
        drawn = _predict_with_checkpoint(str(checkpoint), scan)
        np.testing.assert_allclose(drawn, kept, rtol=1e-6, atol=1e-6)
    scored = score_predictions(predictions, str(dataset["val"]), loaded.eval)
    assert (scored.tp, scored.num_pred, scored.num_gt) == (
        direct.tp,
        direct.num_pred,
        direct.num_gt,
    )
    assert direct.as_dict()["f1"] == written["final_eval"]["f1"]
    capsys.readouterr()
    run_eval(
        argparse.Namespace(
            checkpoint=str(checkpoint), data=str(dataset["val"]), score_threshold=None, nms_iou=None
        )
    )
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("tp", "num_pred", "num_gt", "f1"):
        assert printed[key] == written["final_eval"][key], key


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


def write_job(config: JobConfig, path: Path) -> Path:
    lines = []
    for section, values in config_to_dict(config).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    assert load_config(path) == config
    return path


@pytest.mark.slow
def test_cli_train_does_not_import_ray(dataset, tmp_path):
    path = write_job(job(dataset, tmp_path, "qmt_gmf", num_steps=100), tmp_path / "job.toml")
    code = (
        "import argparse, sys\n"
        "from omnipq.training.local import run_train\n"
        f"run_train(argparse.Namespace(config={str(path)!r}, resume=False, "
        "set=['train.num_steps=2', 'run.name=\"norayrun\"']))\n"
        "assert 'ray' not in sys.modules, sorted(m for m in sys.modules if m.startswith('ray'))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "norayrun" / "metrics.json").read_text())
    assert summary["steps"] == 2 and summary["gmf_mode"] == "sync"
    assert summary["pseudo_labels"]["requested"] > 0

    # omnipq eval prints the metric JSON
    checkpoint = tmp_path / "norayrun" / "checkpoint.pt"
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import argparse; from omnipq.training.predict import run_eval; "
            f"run_eval(argparse.Namespace(checkpoint={str(checkpoint)!r}, "
            f"data={str(dataset['val'])!r}, score_threshold=None, nms_iou=None))",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["num_scans"] == 2 and result["num_gt"] == 8
    assert result["weights"] == "teacher"  # auto: the EMA teacher, as the training's eval
    # The same scans, weights and presampling as the run's own final validation.
    for key in ("tp", "num_pred", "num_gt", "f1"):
        assert result[key] == summary["final_eval"][key], key


@pytest.mark.slow
def test_cli_train_runs_a_ray_job_file_and_makes_its_synthetic_data(tmp_path):
    # One job file runs under either entry point: `omnipq train` on the Ray smoke job
    # generates its [synthesize] folders (16 + 4 rooms) when missing, then trains.
    repo = Path(__file__).resolve().parents[1]
    data = tmp_path / "data"
    done = subprocess.run(
        [sys.executable, "-m", "omnipq", "train", "--config", str(repo / "jobs/smoke.toml")]
        + ["--set", f"data.train={json.dumps(str(data / 'train'))}"]
        + ["--set", f"data.val={json.dumps(str(data / 'val'))}"]
        + ["--set", f"run.out_dir={json.dumps(str(tmp_path / 'runs'))}"]
        + ["--set", "train.num_steps=1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert len(list((data / "train").glob("*.npz"))) == 16
    assert len(list((data / "val").glob("*.npz"))) == 4
    summary = json.loads((tmp_path / "runs" / "smoke" / "metrics.json").read_text())
    assert summary["steps"] == 1 and summary["final_eval"]["num_scans"] == 4


def test_checkpoint_has_teacher_only_for_runs_with_one(dataset, tmp_path):
    from omnipq.training.checkpoint import checkpoint_has_teacher, save_checkpoint
    from omnipq.training.state import build_train_state

    for method, expected in (("supervised", False), ("qmt", True)):
        path = tmp_path / f"{method}.pt"
        save_checkpoint(path, build_train_state(job(dataset, tmp_path, method), "cpu"), {})
        assert checkpoint_has_teacher(path) is expected


def test_run_eval_rejects_unreadable_data(dataset, tmp_path):
    from omnipq.training.checkpoint import save_checkpoint
    from omnipq.training.state import build_train_state

    config = job(dataset, tmp_path, "supervised")
    save_checkpoint(tmp_path / "ck.pt", build_train_state(config, "cpu"), {})
    with pytest.raises(ValueError, match="unreadable"):
        run_eval(
            argparse.Namespace(
                checkpoint=str(tmp_path / "ck.pt"),
                data=str(dataset["train"]),
                score_threshold=None,
                nms_iou=None,
            )
        )


def test_refit_puts_shortened_predictions_back_on_their_walls():
    # Predictions = the GT walls of synthetic rooms cut to 60 % of their width and slid
    # 0.3 m along: no corner is within the metric's 0.4 m. The refit to the scan's points
    # must bring many of them back (not all: a door gap wider than the 0.5 m reach stops a
    # quad growing); 0 steps leaves them as they are. Rooms 1-6: room 0's scan stops below
    # the ceiling, where the refit puts the top at the highest point (a known limit).
    from omnipq.data.synth import generate_room, scan_rng
    from omnipq.evaluation.metric import evaluate_layouts
    from omnipq.geometry.quads import quad_tangent
    from omnipq.training.predict import refine_predictions

    scans = [generate_room("scannet", scan_rng(21, i), f"room{i}") for i in range(1, 7)]
    config = EvalConfig(refine_steps=5)
    shortened = {}
    for scan in scans:
        walls = scan.walls.astype(np.float64)
        cut = walls.copy()
        cut[:, 0:3] += 0.3 * quad_tangent(walls[:, 3:6])
        cut[:, 6] *= 0.6
        shortened[scan.scan_id] = np.concatenate([cut, np.full((len(cut), 1), 0.9)], 1)
    truth = {s.scan_id: s.walls for s in scans}
    before = evaluate_layouts(shortened, truth, config)
    kept = {s.scan_id: refine_predictions(s, shortened[s.scan_id], config) for s in scans}
    after = evaluate_layouts(kept, truth, config)
    off = {s.scan_id: refine_predictions(s, shortened[s.scan_id], EvalConfig()) for s in scans}
    assert all(np.array_equal(off[k], shortened[k]) for k in off)
    assert before.recall == 0 and after.recall > 0.45, (before, after)
    assert after.precision > 0.45


def test_the_support_filter_keeps_exactly_the_quads_covered_enough(dataset, tmp_path):
    """eval.min_coverage (beyond the protocol): the kept walls are the protocol's walls whose
    coverage in the model's view is at least C, in order (predict_scan and evaluate_model
    both post-process through postprocess_scan)."""
    from omnipq.data.preprocess import ensure_normals, sample_scan
    from omnipq.semi.support import quad_point_coverage
    from omnipq.training.predict import PREDICT_SEED, eval_config_from_args, postprocess_scan

    config = job(dataset, tmp_path, "supervised")
    loose = EvalConfig()
    args = argparse.Namespace(
        score_threshold=None, nms_iou=None, refine_steps=None, min_coverage=0.3
    )
    strict = eval_config_from_args(loose, args)
    assert strict.min_coverage == 0.3
    scans = read_folder(str(dataset["val"])).scans
    num_dropped = num_kept = 0
    for scan in scans:
        # Raw quads: the walls, and the walls moved 0.8 m into the room, where no point lies.
        walls = scan.walls.astype(np.float64)
        moved = walls.copy()
        moved[:, 0:3] += 0.8 * walls[:, 3:6]
        raw = np.concatenate([np.concatenate([walls, moved]), np.full((2 * len(walls), 1), 0.9)], 1)
        view = sample_scan(scan, config.model.num_points, PREDICT_SEED)
        everything = postprocess_scan(scan, raw.astype(np.float32), view, loose)
        kept = postprocess_scan(scan, raw.astype(np.float32), view, strict)
        view = ensure_normals(view)
        coverage = quad_point_coverage(
            torch.from_numpy(view.points).double()[None],
            torch.from_numpy(view.normals).double()[None],
            torch.from_numpy(everything[:, :8]).double()[None],
        )[0].numpy()
        np.testing.assert_array_equal(kept, everything[coverage >= 0.3])
        num_dropped += len(everything) - len(kept)
        num_kept += len(kept)
    assert num_dropped > 0 and num_kept > 0, (num_dropped, num_kept)
