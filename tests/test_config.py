"""The config tree: presets, overrides, unknown keys and type errors."""

import pytest

from omnipq.config import (
    ConfigError,
    JobConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    model_preset,
)


def test_default_job_uses_small_preset():
    config = config_from_dict({})
    assert config.model.num_points == model_preset("small")["num_points"]


def test_paper_preset_matches_reference_sizes():
    model = config_from_dict({"model": {"preset": "paper"}}).model
    assert model.num_points == 40000
    assert [sa.num_centers for sa in model.set_abstraction] == [2048, 1024, 512, 256]
    assert [sa.radius for sa in model.set_abstraction] == [0.2, 0.4, 0.8, 1.2]
    assert (model.d_model, model.num_layers, model.num_heads, model.num_proposals) == (
        288,
        6,
        8,
        256,
    )


def test_override_wins_over_preset():
    model = config_from_dict({"model": {"preset": "paper", "num_layers": 2}}).model
    assert model.num_layers == 2 and model.d_model == 288


def test_unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError, match="nsteps"):
        config_from_dict({"train": {"nsteps": 3}})


def test_wrong_type_is_an_error_naming_the_key():
    with pytest.raises(ConfigError, match="train.num_steps"):
        config_from_dict({"train": {"num_steps": "many"}})
    with pytest.raises(ConfigError, match="semi.method"):
        config_from_dict({"semi": {"method": "magic"}})
    with pytest.raises(ConfigError, match="semi.gmf_pick"):
        config_from_dict({"semi": {"gmf_pick": "top"}})
    with pytest.raises(ConfigError, match="semi.gmf_max_label_age"):
        config_from_dict({"semi": {"gmf_max_label_age": -1}})
    with pytest.raises(ConfigError, match="semi.gmf_delivery_lag must be >= 0"):
        config_from_dict({"semi": {"gmf_delivery_lag": -1}})
    with pytest.raises(ConfigError, match="train.seed"):
        config_from_dict({"train": {"seed": -1}})
    with pytest.raises(ConfigError, match="ray.max_data_tasks"):
        config_from_dict({"ray": {"max_data_tasks": -1}})


@pytest.mark.parametrize(
    "table, key, value, message",
    [
        ("model", "num_heads", 0, "model.num_heads: must be > 0, got 0"),
        ("model", "num_proposals", 0, "model.num_proposals: must be > 0"),
        ("model", "dropout", 1.5, r"model.dropout: must be in \[0, 1\)"),
        ("train", "batch_size", 0, "train.batch_size: must be > 0"),
        ("train", "batch_size", -1, "train.batch_size: must be > 0, got -1"),
        ("train", "num_steps", -5, "train.num_steps: must be >= 0"),
        ("train", "num_threads", -2, "train.num_threads"),
        ("optim", "lr", float("nan"), "optim.lr: must be >= 0, got nan"),
        ("optim", "lr", -1e-3, "optim.lr: must be >= 0"),
        ("semi", "ema_max_momentum", 2.0, r"semi.ema_max_momentum: must be in \[0, 1\)"),
        ("eval", "nms_iou", 7.0, r"eval.nms_iou: must be in \[0, 1\]"),
        ("eval", "score_threshold", -0.1, "eval.score_threshold"),
        ("eval", "corner_tolerance", 0.0, "eval.corner_tolerance: must be > 0"),
        ("data", "max_val_scans", -1, "data.max_val_scans"),
        ("data", "presample_points", -100, "data.presample_points"),
        ("ray", "num_workers", 0, "ray.num_workers: must be > 0"),
        ("loss", "positive_radius", float("nan"), "loss.positive_radius: must be > 0, got nan"),
        ("loss", "score_weight", -1.0, "loss.score_weight: must be >= 0"),
        ("loss", "score_class_weights", [-1.0, 0.5], "loss.score_class_weights"),
        ("semi", "support_weight", float("nan"), "semi.support_weight"),
        ("semi", "gmf_reach", float("nan"), "semi.gmf_reach"),
    ],
)
def test_a_value_out_of_its_range_is_an_error_naming_the_key(table, key, value, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict({table: {key: value}})


def test_model_levels_and_augment_ranges_are_checked():
    with pytest.raises(ConfigError, match="scale_min .* is above scale_max"):
        config_from_dict({"data": {"augment": {"scale_min": 1.2, "scale_max": 1.1}}})
    # The first level samples its centres from the view: 512 of a 100-point view cannot be.
    with pytest.raises(ConfigError, match=r"set_abstraction\[0\]: 512 centres from the 100"):
        config_from_dict({"model": {"num_points": 100}})
    levels = [dict(num_centers=64, radius=0.5, num_neighbors=8, mlp=[16])]
    with pytest.raises(ConfigError, match=r"set_abstraction\[1\]: 128 centres from the 64"):
        config_from_dict(
            {"model": {"set_abstraction": [*levels, {**levels[0], "num_centers": 128}]}}
        )
    with pytest.raises(ConfigError, match=r"set_abstraction\[0\]: mlp"):
        config_from_dict({"model": {"set_abstraction": [{**levels[0], "mlp": []}]}})
    with pytest.raises(ConfigError, match=r"set_abstraction\[0\]: num_centers"):
        config_from_dict({"model": {"set_abstraction": [{**levels[0], "radius": -1.0}]}})
    # The presets and every default lie inside the ranges.
    for preset in ("tiny", "small", "paper"):
        config_from_dict({"model": {"preset": preset}})


def test_gmf_on_the_whole_view_is_warned(caplog):
    whole = {"semi": {"method": "qmt_gmf", "gmf_num_candidates": 4096}}
    with caplog.at_level("WARNING", logger="omnipq.config"):
        config_from_dict({**whole, "model": {"num_points": 4096}})
    assert "gmf_num_candidates = 4096" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="omnipq.config"):
        config_from_dict({**whole, "semi": {"method": "qmt_gmf", "gmf_num_candidates": 1024}})
        config_from_dict({"semi": {"method": "qmt", "gmf_num_candidates": 4096}})
        config_from_dict({**whole, "model": {"num_points": 8192}})
    assert "gmf_num_candidates" not in caplog.text


def test_round_trip_through_plain_values():
    config = config_from_dict({"semi": {"method": "qmt_gmf"}, "model": {"preset": "paper"}})
    assert config_from_dict(config_to_dict(config)) == config


def test_every_job_file_loads(tmp_path):
    from pathlib import Path

    from omnipq.config import load_job

    jobs = sorted((Path(__file__).resolve().parents[1] / "jobs").glob("*.toml"))
    assert len(jobs) >= 4
    for job in jobs:
        # load_job also reads the [synthesize] table of the Ray jobs
        assert isinstance(load_job(str(job), [])[0], JobConfig)


def test_bad_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[train\nnum_steps = 3")
    with pytest.raises(ConfigError, match="broken.toml"):
        load_config(path)


def test_outputs_of_a_submitted_job_outlive_its_package_copy(tmp_path, monkeypatch):
    from dataclasses import replace

    from omnipq.config import JobConfig, RunConfig
    from omnipq.job import absolute_local_paths

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    config = replace(JobConfig(), run=replace(RunConfig(), out_dir="runs"))
    config = replace(config, data=replace(config.data, train="data/train"))
    package = tmp_path / "session" / "working_dir_files" / "_ray_pkg_0123abcd"
    submitted = absolute_local_paths(config, cwd=package)
    assert submitted.run.out_dir == str(tmp_path / "home" / "omnipq" / "runs")
    assert submitted.data.train == str(package / "data" / "train")  # uploaded with the job
    direct = absolute_local_paths(config, cwd=tmp_path)
    assert direct.run.out_dir == str(tmp_path / "runs")
    assert direct.data.train == str(tmp_path / "data" / "train")
    assert (
        absolute_local_paths(
            replace(config, run=replace(config.run, out_dir="s3://b/runs")), cwd=package
        ).run.out_dir
        == "s3://b/runs"
    )


def test_job_file_synthesize_table_errors_name_the_file_and_key(tmp_path):
    from omnipq.config import SynthSpec, load_job

    path = tmp_path / "job.toml"
    path.write_text('[synthesize.train]\ndomain = "scannet"\nnum_scans = 3\n')
    assert load_job(path, [])[1] == {"train": SynthSpec("scannet", 3, 0)}
    path.write_text('[synthesize.train]\ndomain = "scannet"\n')
    with pytest.raises(
        ConfigError, match=r"job.toml: synthesize.train: missing key\(s\) \['num_scans'\]"
    ):
        load_job(path, [])
    path.write_text('[synthesize.test]\ndomain = "scannet"\nnum_scans = 3\n')
    with pytest.raises(ConfigError, match=r"job.toml: synthesize: unknown key\(s\) \['test'\]"):
        load_job(path, [])
    path.write_text('[synthesize.val]\ndomain = "arkit"\nnum_scans = "many"\n')
    with pytest.raises(ConfigError, match="synthesize.val.num_scans: expected an integer"):
        load_job(path, [])
    # A bad value from the command line is named with its --set.
    path.write_text("[train]\nnum_steps = 5\n")
    with pytest.raises(
        ConfigError,
        match=r"job.toml with --set train.num_steps=abc: train.num_steps: expected an integer",
    ):
        load_job(path, ["train.num_steps=abc"])


def test_the_command_lines_postprocess_options_are_range_checked():
    import argparse

    from omnipq.config import EvalConfig
    from omnipq.evaluation.predictions import run_score
    from omnipq.training.predict import eval_config_from_args

    flags = dict(score_threshold=None, nms_iou=None, refine_steps=None, min_coverage=None)
    good = eval_config_from_args(EvalConfig(), argparse.Namespace(**{**flags, "nms_iou": 0.3}))
    assert good.nms_iou == 0.3
    for name, value, message in [
        ("nms_iou", 5.0, r"eval.nms_iou: must be in \[0, 1\], got 5.0"),
        ("score_threshold", float("nan"), "eval.score_threshold: .* got nan"),
        ("refine_steps", -3, "eval.refine_steps: must be >= 0"),
        ("min_coverage", 2.0, "eval.min_coverage"),
    ]:
        with pytest.raises(ConfigError, match=message):
            eval_config_from_args(EvalConfig(), argparse.Namespace(**{**flags, name: value}))
    # `omnipq score` refuses them before it reads any file.
    args = argparse.Namespace(predictions="/no/such.json", data="/no/such", nms_iou=-1.0)
    with pytest.raises(ConfigError, match="eval.nms_iou"):
        run_score(args)
