"""The flow training loop on a tiny in-memory dataset: overfitting, resume after a kill, outputs, CLI."""

import json

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from crowdfm.errors import ConfigError, DataError
from crowdfm.models.checkpoint import load_model
from crowdfm.models.flow import FlowModelConfig, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation
from crowdfm.train import flow as train_module
from crowdfm.train.flow import TrainFlowConfig, collate, fit_flow, train_flow
from crowdfm.train.optim import OptimizerConfig
from crowdfm.trajectory import DEFAULT_BASIS

from tiny_configs import TINY_FLOW as TINY

FORWARD = DEFAULT_BASIS.straight_line((0, 0), (0.8, 0.0)).astype(np.float32)
LEFT = DEFAULT_BASIS.fit(np.stack([np.sin(DEFAULT_BASIS.tau) * 2.5, (1 - np.cos(DEFAULT_BASIS.tau)) * 2.5], axis=1)).astype(np.float32)


class TwoTargets(Dataset):
    """Goal ahead -> FORWARD, goal to the left -> LEFT; the valid expert sits in a random slot of three,
    the other slots hold junk that is masked out."""

    def __init__(self, n: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.items = []
        for i in range(n):
            obs = Observation.empty(goal=(5.0, 0.0) if i % 2 == 0 else (0.0, 5.0))
            obs.points[:3] = rng.normal(size=(3, 2)) + (3, 0)
            obs.points_mask[:3] = True
            coeffs = rng.normal(size=(3, 2, 11)).astype(np.float32) * 20  # junk
            mask = np.zeros(3, bool)
            slot = rng.integers(3)
            coeffs[slot], mask[slot] = (FORWARD if i % 2 == 0 else LEFT), True
            self.items.append({**obs.as_dict(), "expert_coeffs": coeffs, "expert_mask": mask})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_collate_picks_only_valid_modes_uniformly():
    item = TwoTargets(1).items[0]
    item = {**item, "expert_coeffs": np.arange(3, dtype=np.float32)[:, None, None] * np.ones((3, 2, 11), np.float32),
            "expert_mask": np.array([True, False, True])}
    batch = collate([item] * 400, np.random.default_rng(0))
    chosen = batch["xi"][:, 0, 0].numpy()
    assert set(np.unique(chosen)) == {0.0, 2.0}
    assert 0.4 < np.mean(chosen == 0.0) < 0.6
    assert batch["points"].shape == (400, 100, 2)
    with pytest.raises(DataError, match="no valid expert mode"):
        collate([{**item, "expert_mask": np.zeros(3, bool)}], np.random.default_rng(0))


def test_overfits_two_targets_and_samples_land_on_them(tmp_path):
    torch.set_num_threads(1)
    config = TrainFlowConfig(steps=150, batch_size=32, optim=OptimizerConfig(lr=5e-3, warmup=20), ema_decay=0.98, val_every=50,
                             ckpt_every=150, progress=False, model=TINY)
    result = fit_flow(TwoTargets(8), TwoTargets(4, seed=1), tmp_path, config)
    train = np.asarray(result.history["train"])
    assert train[-30:].mean() < train[:10].mean() / 10
    assert [s for s, _ in result.history["val"]] == [50, 100, 150]
    model = result.model
    inputs = observation_batch([Observation.empty(goal=(5.0, 0.0)), Observation.empty(goal=(0.0, 5.0))])
    inputs["points"][:, :3] = torch.tensor([[3.0, 0.0]])
    inputs["points_mask"][:, :3] = True
    out = sample(model, model.encode(inputs), 16, steps=5, generator=torch.Generator().manual_seed(0))
    for row, target in enumerate([FORWARD, LEFT]):
        err = np.linalg.norm(DEFAULT_BASIS.positions(out[row].numpy()) - DEFAULT_BASIS.positions(target), axis=-1)
        assert np.median(err) < 0.25, (row, np.median(err))


def test_resume_after_a_kill_is_bit_identical(tmp_path, monkeypatch):
    config = TrainFlowConfig(steps=12, batch_size=8, optim=OptimizerConfig(warmup=2), val_every=4, ckpt_every=6, progress=False, model=TINY, coupling="ot")
    whole = fit_flow(TwoTargets(6), TwoTargets(2, seed=1), tmp_path / "whole", config)

    real_save = train_module.save_model

    def killed(model, directory, meta=None):  # dies right after the first training state is on disk
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "save_model", killed)
    with pytest.raises(KeyboardInterrupt):
        fit_flow(TwoTargets(6), TwoTargets(2, seed=1), tmp_path / "killed", config)
    monkeypatch.setattr(train_module, "save_model", real_save)
    resumed = fit_flow(TwoTargets(6), TwoTargets(2, seed=1), tmp_path / "killed", config)
    assert resumed.history == whole.history
    for name, value in whole.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[name]), name
    with pytest.raises(Exception, match="unet.channels"):  # a different model refuses to resume
        other = TrainFlowConfig(**{**config.__dict__, "model": FlowModelConfig(encoder=TINY.encoder, unet=UNetConfig(channels=(16,), time_dim=8))})
        fit_flow(TwoTargets(6), None, tmp_path / "killed", other)


def test_train_flow_entry_point_writes_outputs(tmp_path):
    before = torch.get_num_threads()
    result = train_flow((TwoTargets(4), TwoTargets(2, seed=1)), str(tmp_path), steps=4, batch_size=4, warmup=1,
                        val_every=2, ckpt_every=2, progress=False, model=TINY, ema=False, torch_threads=1)
    assert torch.get_num_threads() == before  # the thread count is restored
    with pytest.raises(ConfigError, match="torch_threads must be an integer >= 1, got 0"):
        train_flow((TwoTargets(4), None), str(tmp_path / "x"), steps=1, progress=False, model=TINY, torch_threads=0)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"model.safetensors", "config.json", "training_state.pt", "history.json", "loss.png"} <= names
    assert len(json.loads((tmp_path / "history.json").read_text())["train"]) == 4
    loaded = load_model(tmp_path, expected=TINY)
    for name, value in result.model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name])
    assert loaded.normalizer.xi_std[0, 1] > 0.01  # fitted from the training split, not the identity
    assert (tmp_path / "loss.png").read_bytes()[:4] == b"\x89PNG"


def test_fine_tuning_starts_from_the_given_checkpoint_and_keeps_its_normaliser(tmp_path):
    from crowdfm.errors import CheckpointError
    from crowdfm.models.checkpoint import HASH_KEY

    base = TrainFlowConfig(steps=6, batch_size=8, optim=OptimizerConfig(warmup=2), val_every=3, ckpt_every=6,
                           progress=False, model=TINY)
    start = fit_flow(TwoTargets(6), None, tmp_path / "start", base)
    # other data (goals swapped, so a refitted normaliser would differ); a learning rate that barely moves weights
    tune = TrainFlowConfig(steps=2, batch_size=8, optim=OptimizerConfig(lr=1e-9, warmup=1), val_every=2, ckpt_every=2,
                           progress=False, ema=False, init=str(tmp_path / "start"))
    tuned = fit_flow(TwoTargets(6, seed=5), None, tmp_path / "tuned", tune)
    assert tune.model == TINY  # the architecture came from the checkpoint
    for name, value in start.model.state_dict().items():
        if name.startswith("normalizer."):
            assert torch.equal(value, tuned.model.state_dict()[name]), name
        else:
            assert torch.allclose(value, tuned.model.state_dict()[name], atol=1e-6), name
    saved = json.loads((tmp_path / "tuned" / "config.json").read_text())
    start_hash = json.loads((tmp_path / "start" / "config.json").read_text())[HASH_KEY]
    assert saved["meta"]["training"]["init_sha256"] == start_hash
    assert saved["meta"]["training"]["steps"] == 2
    with pytest.raises(CheckpointError, match="unet.channels"):  # model options that contradict the checkpoint
        fit_flow(TwoTargets(6), None, tmp_path / "bad", TrainFlowConfig(
            steps=1, progress=False, init=str(tmp_path / "start"),
            model=FlowModelConfig(encoder=TINY.encoder, unet=UNetConfig(channels=(16,), time_dim=8))))
    with pytest.raises(CheckpointError, match="holds no flow checkpoint"):
        fit_flow(TwoTargets(6), None, tmp_path / "none", TrainFlowConfig(steps=1, progress=False, init=str(tmp_path / "missing")))


class TwoModes(Dataset):
    """One observation, two equally valid experts (FORWARD and LEFT): a bimodal target, whose CFM field is curved,
    so one Euler step of the plain flow lands between the modes."""

    def __init__(self, n: int):
        obs = Observation.empty(goal=(5.0, 2.5))
        item = {**obs.as_dict(), "expert_coeffs": np.stack([FORWARD, LEFT]), "expert_mask": np.ones(2, bool)}
        self.items = [item] * n

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_reflow_makes_one_step_samples_match_the_teachers_five_step_samples(tmp_path):
    """Reflow a trained bimodal model: with one Euler step the student lands closer to the teacher's 5-step
    samples (the same noise) than the teacher itself does with one step."""
    torch.set_num_threads(1)
    config = TrainFlowConfig(steps=200, batch_size=32, optim=OptimizerConfig(lr=5e-3, warmup=20), ema_decay=0.98,
                             val_every=200, ckpt_every=200, progress=False, model=TINY)
    teacher = fit_flow(TwoModes(8), None, tmp_path / "teacher", config).model
    tune = TrainFlowConfig(steps=200, batch_size=32, optim=OptimizerConfig(lr=2e-3, warmup=10), ema_decay=0.98,
                           val_every=100, ckpt_every=200, progress=False, init=str(tmp_path / "teacher"),
                           reflow_steps=5)
    result = fit_flow(TwoModes(8), TwoModes(4), tmp_path / "reflow", tune)
    assert [s for s, _ in result.history["val"]] == [100, 200]
    student = result.model
    inputs = observation_batch([Observation.empty(goal=(5.0, 2.5))])
    z = torch.randn((256, 2, 11), generator=torch.Generator().manual_seed(3))
    g = torch.Generator()

    def draws(model, steps):
        return DEFAULT_BASIS.positions(sample(model, model.encode(inputs), 256, steps=steps, generator=g, noise=z).numpy())

    reference = draws(teacher, 5)
    err_student = np.linalg.norm(draws(student, 1) - reference, axis=-1).mean()
    err_teacher = np.linalg.norm(draws(teacher, 1) - reference, axis=-1).mean()
    assert err_student < 0.85 * err_teacher, (err_student, err_teacher)  # measured 0.106 m against 0.145 m
    with pytest.raises(ConfigError, match="give init"):
        TrainFlowConfig(reflow_steps=5)
    with pytest.raises(ConfigError, match="reflow_steps must be an integer >= 0"):
        TrainFlowConfig(reflow_steps=-1, init="shipped")


def test_cli_signature_parses_and_config_validates():
    tyro = pytest.importorskip("tyro")
    with pytest.raises(SystemExit) as exit_info:
        tyro.cli(train_flow, args=["--help"])
    assert exit_info.value.code == 0
    with pytest.raises(ConfigError, match="coupling must be one of"):
        TrainFlowConfig(coupling="sinkhorn")
    with pytest.raises(ConfigError, match="steps must be an integer >= 1"):
        TrainFlowConfig(steps=0)


def test_train_flow_reads_an_expert_dataset_folder(tmp_path):
    """The CLI path: `data` is a folder of shards read through crowdfm.data.dataset.ExpertDataset."""
    store_module = pytest.importorskip("crowdfm.data.store")
    rng = np.random.default_rng(0)
    samples = [store_module.synthetic_sample(rng, world=f"w{e % 2}", seed=e, step=t) for e in range(6) for t in range(3)]
    store = store_module.ShardStore(tmp_path / "data", schema=store_module.make_schema())
    store.append(store_module.stack_samples(samples))
    result = train_flow(str(tmp_path / "data"), str(tmp_path / "out"), steps=3, batch_size=4, warmup=1, val_every=3,
                        ckpt_every=3, progress=False, model=TINY)
    assert len(result.history["train"]) == 3 and len(result.history["val"]) == 1
    assert np.isfinite(result.history["val"][0][1])
    load_model(tmp_path / "out", expected=TINY)
