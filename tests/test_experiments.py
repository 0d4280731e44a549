"""The experiment grid: cell order and dependencies, locks, resumability, the tables."""

import dataclasses
import json
import os
from pathlib import Path

import pytest

from omnipq.experiments import (
    CONTROL_STUDENT_BASELINE,
    Cell,
    cell_lock,
    cell_overrides,
    common_seed_medians,
    dataset_folders,
    ensure_datasets,
    grid_cells,
    load_grid,
    load_results,
    markdown_tables,
    paired_differences,
    selected_cells,
    stale_keys,
    summarize,
)

ROOT = Path(__file__).resolve().parents[1]


def cell_result(setting, method, fraction, seed, f1, variant="", strict_f1=None, student=None):
    """A finished cell's result.json as the summary reads it (strict F1 = F1 unless given),
    with its student's score when ``student`` is given."""
    result = {
        "setting": setting,
        "method": method,
        "fraction": fraction,
        "seed": seed,
        "variant": variant,
        "summary": {"final_eval": {"f1": f1, "strict_f1": f1 if strict_f1 is None else strict_f1}},
    }
    if student is not None:
        result["student_eval"] = {"f1": student}
    return result


def test_every_method_cell_follows_its_pretrain_cell():
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")
    cells = grid_cells(spec)
    names = [c.name for c in cells]
    assert len(names) == len(set(names))
    for i, cell in enumerate(cells):
        if cell.setting != "pretrain":
            assert names.index(cell.pretrain.name) < i
    # the 10 % row and the omni row of the first seed come first
    first = [c for c in cells[:8] if c.setting != "pretrain"]
    assert {(c.setting, c.fraction, c.seed) for c in first} == {("semi", 0.1, 0), ("omni", 1.0, 0)}


def test_overrides_select_data_and_start_point(tmp_path):
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")
    folders = dataset_folders(spec)
    semi = cell_overrides(Cell("semi", "qmt_gmf", 0.1, 2), spec, folders, tmp_path)
    assert semi["data"]["labelled_fraction"] == 0.1 and semi["data"]["unlabelled"] == ""
    assert semi["train"]["init_checkpoint"].endswith("pretrain-supervised-p0.1-s2/weights.pt")
    omni = cell_overrides(Cell("omni", "qmt_gmf", 1.0, 0), spec, folders, tmp_path)
    assert omni["data"]["unlabelled"] == folders["arkit_train"]
    assert omni["data"]["val"] == folders["arkit_val"]
    baseline = cell_overrides(Cell("omni", "supervised", 1.0, 0), spec, folders, tmp_path)
    assert baseline["data"]["unlabelled"] == ""  # labelled domain only
    control = cell_overrides(Cell("omni", "supervised_ema", 1.0, 0), spec, folders, tmp_path)
    assert control["data"]["unlabelled"] == "" and control["semi"]["method"] == "supervised_ema"
    pretrain = cell_overrides(Cell("pretrain", "supervised", 0.1, 0), spec, folders, tmp_path)
    assert (
        pretrain["train"]["num_steps"] == spec.pretrain_steps
        and "init_checkpoint" not in pretrain["train"]
    )


def test_continuation_lr_scale_sets_the_rates_of_continuations_only(tmp_path):
    from dataclasses import replace

    from omnipq.config import load_config

    spec = load_grid(ROOT / "benchmarks/grids/priority.toml")
    base = load_config(spec.base_job).optim
    scaled = replace(spec, continuation_lr_scale=0.1)
    folders = dataset_folders(spec)
    omni = cell_overrides(Cell("omni", "qmt_gmf", 1.0, 0), scaled, folders, tmp_path)
    assert omni["optim"]["lr"] == pytest.approx(0.1 * base.lr)
    assert omni["optim"]["decoder_lr"] == pytest.approx(0.1 * base.decoder_lr)
    pretrain = cell_overrides(Cell("pretrain", "supervised", 1.0, 0), scaled, folders, tmp_path)
    assert "optim" not in pretrain
    assert "optim" not in cell_overrides(Cell("omni", "qmt_gmf", 1.0, 0), spec, folders, tmp_path)


def test_stale_keys_names_changed_values_only():
    stored = {"optim": {"lr": 0.002, "decoder_lr": 0.001}, "data": {"weights": [0.4, 0.6]}}
    current = {"optim": {"lr": 0.0002, "decoder_lr": 0.001}, "data": {"weights": (0.4, 0.6)}}
    assert stale_keys(stored, current) == ["optim.lr"]
    # A field added to the config since the cell ran is not a change.
    assert stale_keys(stored, {**current, "loss": {"corner_weight": 0.0}}) == ["optim.lr"]
    assert stale_keys(stored, stored) == []
    # Where and under what name a cell ran is not what it ran.
    moved = {**stored, "run": {"out_dir": "elsewhere/cells"}}
    assert stale_keys(moved, {**stored, "run": {"out_dir": "here/cells"}}) == []
    start = {**stored, "train": {"init_checkpoint": "elsewhere/p/checkpoint.pt", "seed": 1}}
    here = {**stored, "train": {"init_checkpoint": "here/p/weights.pt", "seed": 2}}
    assert stale_keys(start, here) == ["train.seed"]


def test_settings_a_method_never_reads_do_not_make_its_cell_stale():
    from omnipq.experiments import method_reads

    # A grid that only changes GMF's candidates reuses the pretraining and the EMA control.
    for method in ("supervised", "supervised_ema", "qmt"):
        assert not method_reads(method, "semi.gmf_num_candidates")
    for method in ("gmf", "qmt_gmf"):
        assert method_reads(method, "semi.gmf_num_candidates")
    assert not method_reads("gmf", "semi.qmt_weight") and method_reads("qmt", "semi.qmt_weight")
    assert not method_reads("supervised_ema", "semi.unlabelled_per_batch")
    assert method_reads("supervised_ema", "semi.ema_max_momentum")
    # The supervised pretraining keeps no teacher: a grid that only changes the momentum
    # reuses it.
    assert not method_reads("supervised", "semi.ema_max_momentum")
    assert method_reads("supervised", "semi.method") and method_reads("supervised", "optim.lr")


def test_only_keeps_the_pretrain_cells_it_needs():
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")
    cells = selected_cells(spec, "omni-")
    assert {c.setting for c in cells} == {"omni", "pretrain"}
    assert all(c.fraction == 1.0 for c in cells)


def test_a_finished_pretraining_starts_its_continuations_only_from_its_own_weights(
    tmp_path, caplog
):
    from omnipq.config import JobConfig, ModelConfig, model_preset
    from omnipq.experiments import PRETRAIN_WEIGHTS, cell_model_file, pretrain_weights_ready
    from omnipq.training.checkpoint import load_model_for_inference, save_checkpoint
    from omnipq.training.state import build_train_state

    config = JobConfig(model=ModelConfig(preset="tiny", **model_preset("tiny")))
    state = build_train_state(config, "cpu")
    old_grid = tmp_path / "pretrain-supervised-p0.1-s0"  # checkpoint only: an older omnipq
    save_checkpoint(old_grid / "checkpoint.pt", state)
    assert pretrain_weights_ready(old_grid)
    model, _ = load_model_for_inference(old_grid / PRETRAIN_WEIGHTS)
    for key, value in state.student_module.state_dict().items():
        assert (model.state_dict()[key] == value).all(), key
    # The diagnostics read a cell's checkpoint (its teacher too) before the bare weights.
    assert cell_model_file(old_grid) == old_grid / "checkpoint.pt"
    (old_grid / "checkpoint.pt").unlink()
    assert cell_model_file(old_grid) == old_grid / PRETRAIN_WEIGHTS
    fresh_clone = tmp_path / "pretrain-supervised-p0.1-s1"  # results only, no weights
    fresh_clone.mkdir()
    (fresh_clone / "result.json").write_text("{}")
    with caplog.at_level("ERROR", logger="omnipq.experiments"):
        assert not pretrain_weights_ready(fresh_clone)
    assert str(fresh_clone) in caplog.text and "neither weights.pt nor checkpoint.pt" in caplog.text
    assert sorted(p.name for p in fresh_clone.iterdir()) == ["result.json"]


def test_lock_is_exclusive(tmp_path):
    with cell_lock(tmp_path / "cell") as first:
        with cell_lock(tmp_path / "cell") as second:
            assert first and not second
    with cell_lock(tmp_path / "cell") as again:
        assert again


def test_lock_of_a_killed_sitting_is_taken_over(tmp_path):
    import subprocess
    import sys

    folder = tmp_path / "cell"
    folder.mkdir()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (folder / "running.lock").write_text(f"{alive.pid}\n")
        with cell_lock(folder) as acquired:
            assert not acquired  # its sitting still runs
    finally:
        alive.kill()
        alive.wait()
    # The same pid, now gone (reaped): the lock is stale and is taken over.
    with cell_lock(folder) as acquired:
        assert acquired
        assert (folder / "running.lock").read_text().split()[0] == str(os.getpid())
    assert not (folder / "running.lock").exists()


def test_a_table_cell_is_the_median_over_seeds_and_half_their_range():
    # Three skewed seeds tell a median (30) from a mean (40).
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")
    table = summarize(
        [
            cell_result("semi", "supervised", 0.1, seed, f1, "", strict_f1=f1 / 2)
            for seed, f1 in enumerate((0.2, 0.7, 0.3))
        ],
        spec,
    )
    assert "| 10 % | 30.0 ± 25.0 (n=3) |" in markdown_tables(table, spec)


def test_cells_are_read_in_seed_order_and_their_lists_follow_it(tmp_path):
    # Twelve seeds: by name alone s10 and s11 would come between s1 and s2.
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")
    for seed in (11, 2, 0, 10, 1):
        folder = tmp_path / f"semi-supervised-p0.1-s{seed}"
        folder.mkdir()
        result = cell_result("semi", "supervised", 0.1, seed, seed / 100)
        (folder / "result.json").write_text(json.dumps(result))
    results = load_results(tmp_path)
    assert [r["seed"] for r in results] == [0, 1, 2, 10, 11]
    assert summarize(results, spec)["fractions"]["0.1"]["baseline"] == [
        seed / 100 for seed in (0, 1, 2, 10, 11)
    ]


def test_summary_groups_f1_by_row_and_method():
    spec = load_grid(ROOT / "benchmarks/grids/paper.toml")

    def result(setting, method, fraction, seed, f1, variant=""):
        return cell_result(setting, method, fraction, seed, f1, variant, strict_f1=f1 / 2)

    table = summarize(
        [
            result("semi", "supervised", 0.1, 0, 0.2),
            result("semi", "supervised", 0.1, 1, 0.3),
            {**result("semi", "qmt_gmf", 0.1, 0, 0.4), "student_eval": {"f1": 0.5}},
            result("pretrain", "supervised", 0.1, 0, 0.1),
            result("omni", "supervised", 1.0, 0, 0.1),
            result("omni", "qmt_gmf", 1.0, 0, 0.2),
            result("omni", "qmt_gmf", 1.0, 1, 0.3),
            result("omni", "supervised_ema", 1.0, 1, 0.25),
            {
                **result("ablation", "supervised_ema", 0.1, 1, 0.35, "ema_control"),
                "student_eval": {"f1": 0.25},
            },
        ],
        spec,
    )
    assert table["fractions"]["0.1"] == {"baseline": [0.2, 0.3], "qmt_gmf": [0.4]}
    assert table["omni"] == {
        "labelled_only": [0.1],
        "qmt_gmf": [0.2, 0.3],
        "supervised_ema": [0.25],
    }
    # Student weights: the baseline's own F1 (no teacher), the stored student score otherwise.
    assert table["student"]["fractions"]["0.1"] == {"baseline": [0.2, 0.3], "qmt_gmf": [0.5]}
    assert table["ablations"] == {"ema_control": [0.35]}
    assert table["student"]["ablations"] == {"ema_control": [0.25]}
    # qmt_gmf ran only with seed 0: paired with seed 0's baseline (0.4 - 0.2); the ablation
    # only with seed 1 (0.35 - 0.3).
    [ablation, semi] = paired_differences(table)
    assert semi[:2] == ("0.1", "qmt_gmf") and semi[2] == [("0", pytest.approx(0.2))]
    assert ablation[:2] == ("0.1", "ema_control") and ablation[2] == [("1", pytest.approx(0.05))]
    # Against the EMA control: nothing else ran with seed 1, so no pairs.
    assert paired_differences(table, "ema_control") == []
    # The omni row pairs likewise: qmt_gmf s0 with labelled_only s0, s1 with the EMA control.
    [(_, method, diffs)] = paired_differences(table, "labelled_only", omni=True)
    assert method == "qmt_gmf" and diffs == [("0", pytest.approx(0.1))]
    paired = paired_differences(table, "supervised_ema", omni=True)
    assert [(m, d) for _, m, d in paired] == [("qmt_gmf", [("1", pytest.approx(0.05))])]
    # The plot compares methods on the seeds they share: seed 0's baseline, not the median
    # of seeds 0 and 1.
    assert common_seed_medians(table, spec) == {"0.1": (1, {"supervised": 0.2, "qmt_gmf": 0.4})}
    text = markdown_tables(table, spec)
    assert "| 10 % | 25.0 ± 5.0 (n=2) | - | - | 40.0 (n=1) |" in text  # one seed: no spread
    assert "| qmt_gmf | s0: +10.0 | +10.0 |" in text and "| qmt_gmf | s1: +5.0 | +5.0 |" in text
    # A row of one teacher method still gets its student table; a baseline alone does not.
    alone = summarize(
        [{**result("semi", "qmt_gmf", 0.1, 0, 0.4), "student_eval": {"f1": 0.5}}], spec
    )
    assert "student weights" in markdown_tables(alone, spec)
    baseline = summarize([result("semi", "supervised", 0.1, 0, 0.2)], spec)
    assert "student weights" not in markdown_tables(baseline, spec)
    # The header says what the cells continue: a pretraining, or nothing (a joint grid).
    assert "800 supervised pretraining steps, then 300 steps" in text
    assert "continues the same pretrained checkpoint" in text
    joint = dataclasses.replace(spec, pretrain_steps=0)
    joint_text = markdown_tables(table, joint)
    assert "300 steps per method from a random initialisation" in joint_text
    assert "pretrain" not in joint_text.split("\n\n")[0]
    assert "starts from the same initial weights" in joint_text
    json.dumps(table)


def test_an_omni_grid_without_labelled_only_pairs_with_the_controls_student():
    spec = load_grid(ROOT / "benchmarks/grids/omni_1000_cand1024.toml")

    def omni(method, seed, f1, student):
        return cell_result("omni", method, 1.0, seed, f1, student=student)

    table = summarize(
        [
            omni("supervised_ema", 0, 0.12, 0.10),
            omni("supervised_ema", 1, 0.14, 0.15),
            omni("qmt_gmf", 0, 0.13, 0.11),
            omni("qmt_gmf", 1, 0.16, 0.14),
        ],
        spec,
    )
    text = markdown_tables(table, spec)
    # the teacher's F1 against the control's teacher (+1.0, +2.0) and its student (+3.0, +1.0)
    assert "| qmt_gmf | s0: +1.0, s1: +2.0 | +1.5 |" in text
    labelled_only = text.split("difference to labelled-only training")[1]
    assert "| qmt_gmf | s0: +3.0, s1: +1.0 | +2.0 |" in labelled_only
    # with a labelled_only cell of its own, that one is the reference
    with_own = summarize(
        [omni("supervised", 0, 0.10, 0.10), omni("supervised_ema", 0, 0.12, 0.10)], spec
    )
    assert "difference to labelled-only training" not in markdown_tables(with_own, spec)


def test_a_row_without_a_baseline_cell_pairs_with_the_controls_student():
    spec = load_grid(ROOT / "benchmarks/grids/long10_1000_cand1024.toml")

    def cell(setting, method, seed, f1, student, variant=""):
        return cell_result(setting, method, 0.1, seed, f1, variant, student=student)

    table = summarize(
        [
            cell("ablation", "supervised_ema", 0, 0.30, 0.32, "ema_control"),
            cell("ablation", "supervised_ema", 1, 0.20, 0.22, "ema_control"),
            cell("ablation", "supervised_ema", 0, 0.29, 0.31, "ema_control_restream"),
            cell("semi", "qmt_gmf", 0, 0.33, 0.34),
            cell("semi", "qmt_gmf", 1, 0.21, 0.23),
        ],
        spec,
    )
    text = markdown_tables(table, spec)
    # against the control's teacher (+3.0, +1.0) and against its student (+1.0, -1.0)
    assert "| 10 % | qmt_gmf | s0: +3.0, s1: +1.0 | +2.0 |" in text
    section = text.split("Difference to the supervised baseline")[1].split("\n\n")[1]
    # only qmt_gmf: the restream cell pairs with the control itself (the noise row)
    assert section.splitlines()[2:] == ["| 10 % | qmt_gmf | s0: +1.0, s1: -1.0 | +0.0 |"]
    # The plot draws that student as the baseline: the median of its 0.32 and 0.22.
    [(n, medians)] = common_seed_medians(table, spec).values()
    assert n == 2 and medians[CONTROL_STUDENT_BASELINE] == pytest.approx(0.27)
    # with a baseline cell of its own, that one is the reference
    own = summarize(
        [
            cell("semi", "supervised", 0, 0.30, 0.30),
            cell("ablation", "supervised_ema", 0, 0.30, 0.32, "ema_control"),
            cell("semi", "qmt_gmf", 0, 0.33, 0.34),
        ],
        spec,
    )
    text = markdown_tables(own, spec)
    assert "Difference to the baseline" in text
    assert "Difference to the supervised baseline" not in text
    assert CONTROL_STUDENT_BASELINE not in common_seed_medians(own, spec)["0.1"][1]


def test_transforms_ablation_is_paired_with_its_unaugmented_control():
    spec = load_grid(ROOT / "benchmarks/grids/long10.toml")

    def ablation(variant, method, seed, f1):
        return cell_result("ablation", method, 0.1, seed, f1, variant)

    table = summarize(
        [
            ablation("qmt_gmf_no_transforms", "qmt_gmf", 0, 0.30),
            ablation("qmt_gmf_no_transforms", "qmt_gmf", 1, 0.20),
            ablation("ema_control_no_augment", "supervised_ema", 0, 0.25),
            ablation("ema_control_no_augment", "supervised_ema", 1, 0.22),
            ablation("ema_control", "supervised_ema", 0, 0.10),
        ],
        spec,
    )
    text = markdown_tables(table, spec)
    row = "| 10 % | qmt_gmf_no_transforms | ema_control_no_augment | s0: +5.0, s1: -2.0 | +1.5 |"
    assert row in text
    # Only the transforms ablation is listed against the unaugmented control.
    after = text.split("matched control")[1]
    assert [line for line in after.splitlines() if line.startswith("| 10 %")] == [row]


def test_a_control_runs_once_at_every_fraction_and_joins_each_row(tmp_path):
    spec = load_grid(ROOT / "benchmarks/grids/long10.toml")
    assert spec.controls == ("ema_control",) and "ema_control" in spec.ablations
    names = [c.name for c in grid_cells(spec)]
    assert len(names) == len(set(names))
    controls = {n for n in names if n.startswith("ablation-ema_control-")}
    expected = {f"ablation-ema_control-p{f:g}-s{s}" for f in spec.fractions for s in spec.seeds}
    assert controls == expected

    def control(fraction, seed, f1):
        return cell_result(
            "ablation",
            "supervised_ema",
            fraction,
            seed,
            f1,
            "ema_control",
            strict_f1=f1 / 2,
            student=f1 + 0.1,
        )

    def semi(method, fraction, seed, f1):
        return {**control(fraction, seed, f1), "setting": "semi", "method": method}

    table = summarize(
        [
            semi("supervised", 0.05, 0, 0.20),
            semi("qmt_gmf", 0.05, 0, 0.26),
            control(0.05, 0, 0.25),
            control(0.1, 0, 0.30),
            semi("supervised", 0.1, 0, 0.28),
        ],
        spec,
    )
    # The 5 % control is in its row, not in the (10 %) ablation table; the 10 % one in both.
    assert table["fractions"]["0.05"]["ema_control"] == [0.25]
    assert table["strict"]["fractions"]["0.05"]["ema_control"] == [0.125]
    assert table["student"]["fractions"]["0.05"]["ema_control"] == [pytest.approx(0.35)]
    assert table["ablations"] == {"ema_control": [0.30]}
    assert table["fractions"]["0.1"]["ema_control"] == [0.30]
    assert common_seed_medians(table, spec)["0.05"] == (
        1,
        {"supervised": 0.20, "qmt_gmf": 0.26, "ema_control": 0.25},
    )
    text = markdown_tables(table, spec)
    assert "| labelled | supervised | qmt_gmf | qmt | gmf | ema_control |" in text
    assert "| 5 % | 20.0 (n=1) | 26.0 (n=1) | - | - | 25.0 (n=1) |" in text
    # qmt_gmf against the control of its own fraction and seed: +1.0 at 5 %.
    assert "| 5 % | qmt_gmf | s0: +1.0 | +1.0 |" in text.split("Difference to ema_control")[1]
    grid = tmp_path / "grid.toml"
    grid.write_text('[grid]\nbase_job = "x"\nnum_steps = 1\ncontrols = ["ema_contrl"]\n')
    with pytest.raises(ValueError, match="unknown ablation 'ema_contrl'"):
        load_grid(grid)


@pytest.mark.slow
def test_smoke_grid_runs_and_resumes(tmp_path, monkeypatch, caplog):
    import argparse

    from omnipq.experiments import run_experiment

    monkeypatch.chdir(tmp_path)
    grid = ROOT / "benchmarks/grids/smoke.toml"
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs/experiment.toml").write_text((ROOT / "jobs/experiment.toml").read_text())
    args = argparse.Namespace(
        grid=str(grid), out="cells", only=None, max_hours=1.0, summarize=False
    )
    assert run_experiment(args) == 0
    results = sorted((tmp_path / "cells").glob("*/result.json"))
    assert len(results) == len(grid_cells(load_grid(grid)))
    records = {p.parent.name: json.loads(p.read_text()) for p in results}
    for name, record in records.items():
        assert (tmp_path / "cells" / name / "weights.pt").exists() == name.startswith("pretrain")
        digests = record["environment"]["data_sha256"]
        assert set(digests) == {
            v
            for k, v in record["config"]["data"].items()
            if k in ("train", "unlabelled", "val") and v
        }
    # One folder, one digest in every cell; the two domains' validation sets differ.
    val = {
        d
        for r in records.values()
        for f, d in r["environment"]["data_sha256"].items()
        if "val" in f
    }
    assert len(val) == 2
    stamps = [p.stat().st_mtime for p in results]
    assert run_experiment(args) == 0  # finished cells are skipped
    assert [p.stat().st_mtime for p in results] == stamps
    # The same cells under other settings are never overwritten: they are named and skipped.
    changed = tmp_path / "changed.toml"
    changed.write_text(grid.read_text().replace("[grid]", "[grid]\ncontinuation_lr_scale = 0.5"))
    with caplog.at_level("ERROR", logger="omnipq.experiments"):
        assert run_experiment(argparse.Namespace(**{**vars(args), "grid": str(changed)})) == 0
    assert [p.stat().st_mtime for p in results] == stamps
    assert "optim.lr" in caplog.text and "use another --out" in caplog.text
    table = json.loads((tmp_path / "semi.json").read_text())
    assert set(table["fractions"]["0.5"]) == {"baseline", "qmt_gmf"}


def test_datasets_are_regenerated_when_their_domain_statistics_change(
    tmp_path, monkeypatch, caplog
):
    from dataclasses import replace

    import numpy as np

    from omnipq.data import synth

    grid = tmp_path / "grid.toml"
    grid.write_text(
        '[grid]\nbase_job = "jobs/experiment.toml"\nnum_steps = 1\n'
        f'[data]\nroot = "{tmp_path / "data"}"\nnum_scannet_train = 1\nnum_scannet_val = 1\n'
        "num_arkit_train = 1\nnum_arkit_val = 1\n"
    )
    spec = load_grid(grid)
    folders = ensure_datasets(spec)
    files = {k: next(Path(v).glob("*.npz")) for k, v in folders.items()}
    stamps = {k: f.stat().st_mtime_ns for k, f in files.items()}
    walls = np.load(files["arkit_val"])["walls"]
    ensure_datasets(spec)  # up to date: nothing rewritten
    assert {k: f.stat().st_mtime_ns for k, f in files.items()} == stamps
    rotated = replace(synth.DOMAINS["arkit"], random_yaw=True)
    monkeypatch.setitem(synth.DOMAINS, "arkit", rotated)
    with caplog.at_level("WARNING", logger="omnipq.experiments"):
        ensure_datasets(spec)
    assert folders["arkit_val"] in caplog.text and folders["scannet_val"] not in caplog.text
    assert files["scannet_val"].stat().st_mtime_ns == stamps["scannet_val"]
    regenerated = np.load(files["arkit_val"])["walls"]
    assert regenerated.shape == walls.shape and not np.allclose(regenerated, walls)
    manifest = json.loads((Path(folders["arkit_val"]) / "synth.json").read_text())
    assert manifest["params"]["random_yaw"] is True and manifest["num_scans"] == 1


@pytest.mark.parametrize(
    "path", sorted((ROOT / "benchmarks/grids").glob("*.toml")), ids=lambda p: p.name
)
def test_every_committed_grid_loads_and_lists_its_cells(path):
    spec = load_grid(path)
    cells = grid_cells(spec)
    assert cells, path
    names = [c.name for c in cells]
    assert len(names) == len(set(names)), f"{path}: a cell is listed twice"
    if spec.pretrain_steps > 0:  # every continuation comes after the pretraining it starts from
        for cell in cells:
            if cell.setting != "pretrain":
                assert names.index(cell.pretrain.name) < names.index(cell.name)
