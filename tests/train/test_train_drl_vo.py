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


def test_ctrl_c_on_a_run_with_env_workers_is_a_one_line_stop(tmp_path):
    """A terminal's Ctrl-C is SIGINT to the whole process group, the env workers included: the run stops with the
    CLI's one line and status 130, no traceback (the workers ignore SIGINT; the main process closes them)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "crowdfm.cli", "train-drl-vo", "--out", str(out), "--steps", "100000", "--envs", "2",
           "--scenario", "plaza", "--agents", "2", "--n-steps", "16", "--batch-size", "8", "--epochs", "1",
           "--checkpoint-every", "32", "--curve-every", "32", "--no-progress"]
    # a shell's background job (`cmd &`) starts with SIGINT ignored and passes that on: give the run a terminal's
    # default, as a user's Ctrl-C meets it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out / "checkpoint.zip").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)  # the workers are up and stepping once a checkpoint was written
    assert proc.poll() is None, proc.communicate()
    time.sleep(2.0)  # well into the rollouts, where a step is in flight most of the time
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("train-drl-vo hung after Ctrl-C (closing the env workers)")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err


def test_stopping_the_workers_does_not_wait_for_a_step_half_answered():
    """The case that hung SB3's close(): a step in flight, one worker's answer already read (Ctrl-C between two
    recv calls). `_stop_workers` ends both workers at once."""
    import threading

    import gymnasium as gym
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecMonitor

    from crowdfm.train.drl_vo import _stop_workers

    vec = VecMonitor(SubprocVecEnv([lambda: gym.make("CartPole-v1")] * 2, start_method="fork"))
    vec.reset()
    inner = vec.venv
    inner.step_async([0, 1])
    inner.remotes[0].recv()  # one answer read; inner.waiting stays True
    done = threading.Event()
    threading.Thread(target=lambda: (_stop_workers(vec), done.set()), daemon=True).start()
    assert done.wait(20), "_stop_workers waited for an answer already read"
    assert inner.closed and not any(p.is_alive() for p in inner.processes)
