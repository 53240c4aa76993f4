"""`crowdfm train-drl-vo`: DRL-VO's PPO (stable-baselines3, `pip install 'crowdfm[rl]'`) on `DrlVoEnv`.

PPO as DRL-VO trains from scratch (`drl_vo_train.py`, the line its maintainer endorses): lr 1e-3, n_steps 512 (per
env), batch 128, 10 epochs, gamma 0.99, GAE lambda 0.95, clip 0.2, SB3's other defaults (entropy 0, value 0.5,
grad norm 0.5, orthogonal init); the policy MLP [256] and value MLP [128] (Tanh) over a features extractor:
"small" (the CPU-trainable CNN) or "full" (DRL-VO's custom_cnn_full), `crowdfm.models.drl_vo`.

The output folder:
    train.json          the configuration (a resumed run must match it)
    checkpoint.zip      the SB3 model (policy, value, optimiser, step count), every `checkpoint_every` steps
    episodes.csv        one row per finished episode: step, return, length, outcome
    curve.csv, curve.png  per `curve_every` (10k) steps: episodes, mean return, success / collision / timeout rate
    policy/             the exported actor (model.safetensors + config.json), what `--planner drl-vo` loads
Killed and started again with the same --out, it resumes from checkpoint.zip (episodes after it are dropped from
episodes.csv and run again; the environments start new episodes).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Literal

import numpy as np

from crowdfm.errors import ConfigError, DataError
from crowdfm.io import atomic_write, ensure_output_dir, write_json_atomic
from crowdfm.models.drl_vo import DrlVoActor, DrlVoNetConfig, make_extractor, save_actor
from crowdfm.threads import check_threads

EPISODE_FIELDS = ("step", "return", "length", "outcome")
CURVE_FIELDS = ("steps", "episodes", "return_mean", "success_rate", "collision_rate", "timeout_rate", "length_mean")


@dataclasses.dataclass(frozen=True)
class TrainDrlVoConfig:
    extractor: str = "small"
    scenario: str = "lobby_35"
    agents: int = 34
    envs: int = 2
    seed: int = 0
    lr: float = 1e-3
    n_steps: int = 512
    batch_size: int = 128
    epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    max_speed: float = 0.5

    def __post_init__(self):
        DrlVoNetConfig(extractor=self.extractor)
        for name in ("agents", "envs", "n_steps", "batch_size", "epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "agents" else 1):
                raise ConfigError(f"train-drl-vo {name} must be a positive integer, got {v!r}")
        for name in ("lr", "max_speed", "clip"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"train-drl-vo {name} must be a positive number, got {v!r}")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not (0 < v <= 1):
                raise ConfigError(f"train-drl-vo {name} must be in (0, 1], got {v!r}")


def _sb3():
    try:
        import stable_baselines3
    except ImportError:
        raise ConfigError("train-drl-vo needs stable-baselines3: pip install 'crowdfm[rl]'") from None
    return stable_baselines3


def extractor_class():
    """The SB3 features extractor around `crowdfm.models.drl_vo`'s CNNs (parameters under `net.`)."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class DrlVoExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space, extractor: str = "small", features_dim: int = 256):
            super().__init__(observation_space, features_dim)
            self.net = make_extractor(DrlVoNetConfig(extractor=extractor, features_dim=features_dim))

        def forward(self, observations):
            return self.net(observations)  # (B, 19202) -> (B, features_dim)

    return DrlVoExtractor


def policy_kwargs(extractor: str) -> dict:
    net = DrlVoNetConfig(extractor=extractor)
    return {"features_extractor_class": extractor_class(),
            "features_extractor_kwargs": {"extractor": extractor, "features_dim": net.features_dim},
            "net_arch": {"pi": list(net.pi), "vf": list(net.vf)}}


def _make_env(scenario: str, agents: int, max_speed: float, torch_threads: int, worker: bool = False):
    def build():
        from crowdfm.threads import set_torch_threads
        from crowdfm.train.drl_vo_env import DrlVoEnv

        if worker:  # Ctrl-C reaches the whole process group: the main process stops the workers, they do not die mid-step
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        set_torch_threads(torch_threads)  # the env's safety check runs small torch ops
        return DrlVoEnv(scenario=scenario, agents=agents, max_speed=max_speed)

    return build


def make_vec_env(config: TrainDrlVoConfig, torch_threads: int = 1):
    """`config.envs` DrlVoEnv in worker processes (SubprocVecEnv; one env: in this process), with episode stats."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    worker = config.envs > 1
    fns = [_make_env(config.scenario, config.agents, config.max_speed, torch_threads, worker) for _ in range(config.envs)]
    vec = SubprocVecEnv(fns, start_method="forkserver") if worker else DummyVecEnv(fns)
    return VecMonitor(vec)


def _stop_workers(vec) -> None:
    """End the env worker processes without their answers. SubprocVecEnv.close() first collects the results of a
    step in flight, and after a Ctrl-C between two workers' answers it waits forever for the one already read."""
    inner = getattr(vec, "venv", vec)  # VecMonitor -> SubprocVecEnv (or DummyVecEnv: no processes)
    processes = getattr(inner, "processes", None)
    if processes is None:
        vec.close()
        return
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(5)
    for remote in getattr(inner, "remotes", []):
        remote.close()
    inner.closed = True


def export_policy(model, extractor: str, directory: str | os.PathLike, meta: dict | None = None) -> Path:
    """The SB3 model's actor (features extractor, policy MLP, action head, log-std) as a `DrlVoActor` in
    `directory` (model.safetensors + config.json)."""
    actor = DrlVoActor(DrlVoNetConfig(extractor=extractor))
    state = model.policy.state_dict()
    tensors = {}
    for key, value in state.items():
        if key.startswith("features_extractor.net."):
            tensors["features_extractor." + key[len("features_extractor.net."):]] = value
        elif key.startswith(("mlp_extractor.policy_net.", "action_net.")) or key == "log_std":
            tensors[key] = value
    from crowdfm.models.checkpoint import load_state

    load_state(actor, {k: v.detach().cpu() for k, v in tensors.items()}, source="the PPO policy")
    return save_actor(actor, directory, meta=meta)


# ------------------------------------------------------------------------------------------------ curves
def read_episodes(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{"step": int(r["step"]), "return": float(r["return"]), "length": int(r["length"]),
                 "outcome": r["outcome"]} for r in csv.DictReader(f)]


def write_episodes(path: Path, rows: list[dict]) -> None:
    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, EPISODE_FIELDS)
            w.writeheader()
            w.writerows(rows)

    atomic_write(path, write)


def curve(rows: list[dict], every: int) -> list[dict]:
    """Per block of `every` steps (by the step an episode ended at; the last block may be partial): the
    episodes that ended in it, their mean return and length, and the success / collision / timeout rates."""
    blocks: dict[int, list[dict]] = {}
    for r in rows:
        blocks.setdefault(max(1, math.ceil(r["step"] / every)) * every, []).append(r)
    out = []
    for end in sorted(blocks):
        eps = blocks[end]
        n = len(eps)
        out.append({"steps": end, "episodes": n, "return_mean": float(np.mean([e["return"] for e in eps])),
                    "success_rate": sum(e["outcome"] == "success" for e in eps) / n,
                    "collision_rate": sum(e["outcome"].startswith("collision") for e in eps) / n,
                    "timeout_rate": sum(e["outcome"] == "timeout" for e in eps) / n,
                    "length_mean": float(np.mean([e["length"] for e in eps]))})
    return out


def write_curve(out: Path, rows: list[dict], every: int) -> list[dict]:
    """curve.csv and curve.png (return; success and collision rates) of the episodes so far."""
    points = curve(rows, every)

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, CURVE_FIELDS)
            w.writeheader()
            w.writerows({k: (round(v, 4) if isinstance(v, float) else v) for k, v in p.items()} for p in points)

    atomic_write(out / "curve.csv", write)
    if points:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps = np.array([p["steps"] for p in points]) / 1e3
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
        a.plot(steps, [p["return_mean"] for p in points], marker=".")
        a.set(xlabel="env steps (k)", ylabel="mean episode return", title="DRL-VO PPO: return")
        for key, label in (("success_rate", "success"), ("collision_rate", "collision"), ("timeout_rate", "timeout")):
            b.plot(steps, [p[key] for p in points], marker=".", label=label)
        b.set(xlabel="env steps (k)", ylabel="rate per block", ylim=(-0.02, 1.02), title=f"outcomes per {every // 1000}k steps")
        b.legend()
        fig.tight_layout()
        atomic_write(out / "curve.png", lambda p: fig.savefig(p, dpi=100, format="png"))
        plt.close(fig)
    return points


# ------------------------------------------------------------------------------------------------ training
def _callback(out: Path, rows: list[dict], total: int, checkpoint_every: int, curve_every: int, extractor: str,
              meta: dict, progress: bool):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Logger(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=self.num_timesteps, unit="step", disable=not progress,
                            desc="train-drl-vo", mininterval=30)
            self.last_saved = self.num_timesteps
            self.last_curve = self.num_timesteps
            self.clock = (time.perf_counter(), self.num_timesteps)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    rows.append({"step": self.num_timesteps, "return": round(float(info["episode"]["r"]), 4),
                                 "length": int(info["episode"]["l"]), "outcome": str(info.get("outcome"))})
            self.bar.update(self.training_env.num_envs)
            if self.num_timesteps - self.last_curve >= curve_every:
                self.last_curve = self.num_timesteps
                t0, s0 = self.clock
                rate = (self.num_timesteps - s0) / max(time.perf_counter() - t0, 1e-9)
                self.clock = (time.perf_counter(), self.num_timesteps)
                points = write_curve(out, rows, curve_every)
                last = points[-1] if points else None
                text = "no episode yet" if last is None else (
                    f"block {last['steps']}: {last['episodes']} episodes, return {last['return_mean']:.2f}, success "
                    f"{last['success_rate']:.2f}, collision {last['collision_rate']:.2f}, timeout {last['timeout_rate']:.2f}")
                self.bar.write(f"step {self.num_timesteps}: {rate:.1f} env steps/s; {text}")
            if self.num_timesteps - self.last_saved >= checkpoint_every:
                self.last_saved = self.num_timesteps
                save(self.model)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    def save(model) -> None:
        def write(tmp: Path) -> None:
            with tmp.open("wb") as f:
                model.save(f)

        atomic_write(out / "checkpoint.zip", write)
        write_episodes(out / "episodes.csv", [r for r in rows if r["step"] <= model.num_timesteps])
        write_curve(out, rows, curve_every)
        export_policy(model, extractor, out / "policy", meta={**meta, "steps": int(model.num_timesteps)})

    return Logger(), save


def train_drl_vo(
    out: str,
    steps: int = 2_000_000,
    extractor: Literal["small", "full"] = "small",
    envs: int = 2,
    scenario: str = "lobby_35",
    agents: int = 34,
    seed: int = 0,
    lr: float = 1e-3,
    n_steps: int = 512,
    batch_size: int = 128,
    epochs: int = 10,
    max_speed: float = 0.5,
    checkpoint_every: int = 20_000,
    curve_every: int = 10_000,
    torch_threads: int = 1,
    device: str = "cpu",
    resume: bool = True,
    progress: bool = True,
) -> dict:
    """Train the DRL-VO policy with PPO in the lobby and export it to OUT/policy (resumable).

    Args:
        out: output folder (train.json, checkpoint.zip, episodes.csv, curve.csv, curve.png, policy/).
        steps: total environment steps (over all envs).
        extractor: "small" (CPU-trainable CNN) or "full" (DRL-VO's custom_cnn_full, for a GPU).
        envs: environments in parallel worker processes.
        scenario: training world (DRL-VO: the lobby).
        agents: pedestrians (DRL-VO: 34).
        seed: seed of PPO, the networks' initial weights and the environments.
        lr: Adam learning rate (DRL-VO from scratch: 1e-3).
        n_steps: rollout steps per env between updates (512).
        batch_size: minibatch size (128).
        epochs: optimisation epochs per rollout (10).
        max_speed: the policy's top speed in training, m/s (DRL-VO: 0.5).
        checkpoint_every: steps between checkpoints (and exports of the policy).
        curve_every: steps per point of the learning curve (10k).
        torch_threads: torch threads in this process and in each env worker.
        device: torch device of the networks ("cpu", "cuda").
        resume: continue from OUT/checkpoint.zip when it exists.
        progress: show a progress bar.
    """
    _sb3()
    import torch
    from stable_baselines3 import PPO

    config = TrainDrlVoConfig(extractor=extractor, scenario=scenario, agents=agents, envs=envs, seed=seed, lr=lr,
                              n_steps=n_steps, batch_size=batch_size, epochs=epochs, max_speed=max_speed)
    for name, value in (("steps", steps), ("checkpoint_every", checkpoint_every), ("curve_every", curve_every)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"train-drl-vo {name} must be a positive integer, got {value!r}")
    check_threads(torch_threads)
    torch.set_num_threads(torch_threads)
    folder = ensure_output_dir(out, "out")
    saved = folder / "train.json"
    record = dataclasses.asdict(config)
    if saved.exists() and resume:
        try:
            old = json.loads(saved.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DataError(f"{saved} is unreadable ({e}); delete it to start over, or use another --out") from None
        if not isinstance(old, dict):
            raise DataError(f"{saved} must hold a JSON object, got {type(old).__name__}; delete it or use another --out")
        for key, value in record.items():
            if old.get(key) != value:
                raise ConfigError(f"{saved} was written for {key}={old.get(key)!r}, this run has {key}={value!r}; "
                                  "use another --out to start a new run")
    write_json_atomic(saved, record, indent=1)

    vec = make_vec_env(config, torch_threads)
    checkpoint = folder / "checkpoint.zip"
    try:
        if resume and checkpoint.exists():
            model = PPO.load(checkpoint, env=vec, device=device)
            model.set_random_seed(seed + int(model.num_timesteps))
            rows = [r for r in read_episodes(folder / "episodes.csv") if r["step"] <= model.num_timesteps]
        else:
            model = PPO("MlpPolicy", vec, learning_rate=lr, n_steps=n_steps, batch_size=batch_size, n_epochs=epochs,
                        gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip, seed=seed,
                        policy_kwargs=policy_kwargs(extractor), device=device, verbose=0)
            rows = []
        meta = {"trained_by": "crowdfm train-drl-vo", **record}
        callback, save = _callback(folder, rows, steps, checkpoint_every, curve_every, extractor, meta, progress)
        remaining = steps - int(model.num_timesteps)
        start = time.perf_counter()
        done_before = int(model.num_timesteps)
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=False)
        save(model)
    except BaseException:  # Ctrl-C or an error mid-step: SB3's close() would wait for answers that may never come
        _stop_workers(vec)
        raise
    vec.close()
    elapsed = time.perf_counter() - start
    points = curve(rows, curve_every)
    rate = (int(model.num_timesteps) - done_before) / max(elapsed, 1e-9)
    print(f"train-drl-vo: {int(model.num_timesteps)} steps, {len(rows)} episodes, {rate:.1f} env steps/s this run; "
          f"policy in {folder / 'policy'}")
    return {"steps": int(model.num_timesteps), "episodes": len(rows), "curve": points, "steps_per_s": rate}
