"""DRL-VO's networks: shapes, the input split, checkpoints, and the export from a stable-baselines3 policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.drl_vo import (
    DrlVoActor,
    DrlVoNetConfig,
    FullCNN,
    SmallCNN,
    load_actor,
    save_actor,
    split_observation,
)


def test_the_grid_stacks_scan_first_then_the_two_pedestrian_channels():
    obs = torch.zeros(1, 19202)
    obs[0, :6400] = 1.0  # ped vx
    obs[0, 6400:12800] = 2.0  # ped vy
    obs[0, 12800:19200] = 3.0  # scan
    obs[0, 19200:] = torch.tensor([4.0, 5.0])
    grid, goal = split_observation(obs)
    assert grid.shape == (1, 3, 80, 80)
    assert [float(grid[0, k].unique()) for k in range(3)] == [3.0, 1.0, 2.0]
    assert goal.tolist() == [[4.0, 5.0]]
    with pytest.raises(ConfigError, match="19202"):
        split_observation(torch.zeros(2, 100))


@pytest.mark.parametrize("cls", [SmallCNN, FullCNN])
def test_extractors_map_a_batch_to_256_features(cls):
    torch.manual_seed(0)
    net = cls().eval()
    with torch.no_grad():
        out = net(torch.randn(2, 19202))
    assert out.shape == (2, 256) and torch.all(out >= 0)  # ReLU head


def test_the_full_cnn_has_drl_vo_s_layout():
    net = FullCNN()
    assert [type(b).__name__ for b in net.layer1] == ["Bottleneck", "Bottleneck"]
    assert net.layer2.body[-1].num_features == 256 and net.layer3.body[-1].num_features == 512
    assert net.skip3[0].stride == (4, 4) and net.skip2[0].stride == (2, 2)
    assert net.head[0].in_features == 514
    assert all(float(b.body[-1].weight.detach().abs().max()) == 0 for b in net.modules() if type(b).__name__ == "Bottleneck")


def test_config_validation():
    with pytest.raises(ConfigError, match="extractor"):
        DrlVoNetConfig(extractor="resnet")
    with pytest.raises(ConfigError, match="pi"):
        DrlVoNetConfig(pi=(0,))


def test_actor_round_trip_and_a_corrupted_file(tmp_path):
    torch.manual_seed(1)
    actor = DrlVoActor().eval()
    save_actor(actor, tmp_path, meta={"steps": 3})
    loaded = load_actor(tmp_path)
    x = torch.randn(3, 19202)
    with torch.no_grad():
        for a, b in zip(actor(x), loaded(x)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    data = bytearray((tmp_path / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (tmp_path / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_actor(tmp_path)


def test_the_exported_actor_reproduces_the_sb3_policy_s_distribution(tmp_path):
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym
    from stable_baselines3 import PPO

    from crowdfm.train.drl_vo import export_policy, policy_kwargs

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(-1e3, 1e3, (19202,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(19202, np.float32), {}

        def step(self, action):
            return np.zeros(19202, np.float32), 0.0, True, False, {}

    model = PPO("MlpPolicy", Dummy(), policy_kwargs=policy_kwargs("small"), n_steps=8, batch_size=8, seed=0)
    with torch.no_grad():
        model.policy.log_std.fill_(-0.7)
    export_policy(model, "small", tmp_path)
    actor = load_actor(tmp_path)
    x = torch.randn(4, 19202)
    model.policy.set_training_mode(False)
    with torch.no_grad():
        dist = model.policy.get_distribution(x).distribution
        mean, std = actor(x)
    torch.testing.assert_close(mean, dist.mean, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(std, dist.stddev, rtol=1e-6, atol=1e-6)
