"""`crowdfm train-drl-vo`: a tiny PPO run that trains, exports, resumes and refuses a changed configuration; the
learning curve's blocks."""

from __future__ import annotations

import json

import pytest

from crowdfm.errors import ConfigError
from crowdfm.train.drl_vo import curve, read_episodes

pytest.importorskip("stable_baselines3")

TINY = {"scenario": "plaza", "agents": 2, "envs": 1, "n_steps": 16, "batch_size": 8, "epochs": 1,
        "checkpoint_every": 16, "curve_every": 16, "progress": False}


def test_curve_blocks_by_the_step_an_episode_ended():
    rows = [{"step": 5, "return": 1.0, "length": 5, "outcome": "success"},
            {"step": 10, "return": 3.0, "length": 5, "outcome": "collision_pedestrian"},
            {"step": 11, "return": -1.0, "length": 1, "outcome": "timeout"}]
    points = curve(rows, every=10)
    assert [p["steps"] for p in points] == [10, 20]
    assert points[0] == {"steps": 10, "episodes": 2, "return_mean": 2.0, "success_rate": 0.5, "collision_rate": 0.5,
                         "timeout_rate": 0.0, "length_mean": 5.0}
    assert points[1]["timeout_rate"] == 1.0


def test_tiny_training_exports_resumes_and_refuses_a_changed_config(tmp_path):
    from crowdfm.planning.drl_vo import DrlVoConfig, DrlVoPlanner
    from crowdfm.train.drl_vo import train_drl_vo

    out = tmp_path / "run"
    first = train_drl_vo(str(out), steps=64, **TINY)
    assert first["steps"] == 64
    for name in ("train.json", "checkpoint.zip", "episodes.csv", "curve.csv", "policy/model.safetensors"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "policy" / "config.json").read_text())["meta"]
    assert meta["steps"] == 64 and meta["trained_by"] == "crowdfm train-drl-vo" and meta["extractor"] == "small"
    second = train_drl_vo(str(out), steps=128, **TINY)  # resumes from the 64-step checkpoint
    assert second["steps"] == 128
    assert json.loads((out / "policy" / "config.json").read_text())["meta"]["steps"] == 128
    assert all(r["step"] <= 128 for r in read_episodes(out / "episodes.csv"))
    DrlVoPlanner(DrlVoConfig(checkpoint=str(out / "policy")))  # the export loads as the planner
    with pytest.raises(ConfigError, match="lr"):
        train_drl_vo(str(out), steps=192, lr=5e-5, **TINY)


def test_a_damaged_train_json_is_a_one_line_error(tmp_path):
    from crowdfm.errors import DataError
    from crowdfm.train.drl_vo import train_drl_vo

    (tmp_path / "train.json").write_text("{not json")
    with pytest.raises(DataError, match="train.json"):
        train_drl_vo(str(tmp_path), steps=16, **TINY)
