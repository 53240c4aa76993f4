"""The learned scoring function (paper III-D.2): pick, among K candidate trajectories, the most human-like one.

    scorer = Scorer(ScorerConfig())
    logits = scorer(inputs, candidates, candidates_mask)      # inputs: crowdfm.models.inputs batch -> (B, K)
    tokens = scorer.encode(inputs)                             # or encode once ...
    logits = scorer.score(candidates, tokens, candidates_mask, inputs["velocity"])  # ... score several sets
    loss = scorer_loss(logits, paths, expert_path, optimizer_cost, lam=0.1, candidates_mask=mask)

Architecture:
    trajectory encoder : candidate (2, n+1) normalised (with `relative_to_velocity`, also its difference from
                         the ego's constant-velocity path: 4 channels) -> 1D convs over the control points
                         -> mean pool -> MLP -> one token per candidate (B, K, D)
    context encoder    : `crowdfm.models.encoders.ContextEncoder`, the flow model's (static, dynamic, goal and,
                         if enabled, velocity tokens) -> (B, T, D_ctx), projected to D when the widths differ
    history (optional) : with `history`, two more context tokens (`HistoryEncoder`): the ego's own recent path (its
                         odometry; for a person, their own past) and its neighbours' recent paths, pooled
    modality types     : a learned embedding added per token kind: traj, static, dynamic, goal (, velocity)
                         (, ego past, peds past)
    fusion             : Transformer encoder (8 heads, 4 layers) over [K trajectory tokens, T context tokens]
    head               : MLP on each trajectory output token -> one logit per candidate

There is no positional encoding over the candidates, so the scorer is permutation-equivariant: permuting the
candidates permutes the logits. Padded candidates (mask False) are key-padding-masked (no other token attends
to them) and get logit -inf. The scorer owns a `Normalizer`: candidates are normalised with its xi statistics
and the raw inputs with its input statistics before the context encoder. To borrow the flow model's encoders
(as the paper does), copy them: `scorer.encoder.load_state_dict(flow.encoder.state_dict())` and
`scorer.normalizer.load_state_dict(flow.normalizer.state_dict())` (same `EncoderConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.models.encoders import ContextEncoder, EncoderConfig, mlp, transformer
from crowdfm.models.normalizer import Normalizer
from crowdfm.trajectory import mean_waypoint_distance


@dataclass
class ScorerConfig:
    """Widths and depths of the scorer."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """the context encoder (the same architecture as the flow model's)"""
    num_coeffs: int = 11
    """Bernstein coefficients per axis of a candidate (order + 1)"""
    d_model: int = 64
    """width D of the scorer's tokens"""
    traj_channels: int = 64
    """channels of the trajectory encoder's 1D convolutions"""
    traj_layers: int = 2
    """number of 1D convolutions (kernel 3) over the control points"""
    num_heads: int = 8
    """attention heads of the fusion Transformer"""
    num_layers: int = 4
    """layers of the fusion Transformer"""
    ff_mult: int = 2
    """Transformer feed-forward width as a multiple of d_model"""
    dropout: float = 0.0
    """dropout inside the Transformer"""
    min_std: float = 1e-3
    """floor of the normaliser's standard deviations"""
    relative_to_velocity: bool = False
    """give the trajectory encoder, besides each normalised candidate, its difference from the constant-velocity
    path of the ego (4 input channels instead of 2): how far each candidate departs from keeping one's pace"""
    horizon: float = 5.0
    """the candidates' horizon T, s (for the constant-velocity path's coefficients)"""
    history: bool = False
    """also see the recent past (`HistoryEncoder`): the score then needs a `history` batch (`HISTORY_SHAPES`)"""
    past_times: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5)
    """seconds before the present of the history's positions (`crowdfm.data.human.PAST_TIMES`)"""

    def __post_init__(self):
        if isinstance(self.encoder, dict):
            self.encoder = EncoderConfig(**self.encoder)
        self.past_times = tuple(float(t) for t in self.past_times)
        if not self.past_times or not all(math.isfinite(t) and t > 0 for t in self.past_times):
            raise ConfigError(f"ScorerConfig.past_times must be positive finite seconds, got {self.past_times!r}")
        for name in ("num_coeffs", "d_model", "traj_channels", "traj_layers", "num_heads", "num_layers", "ff_mult"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"ScorerConfig.{name} must be an integer >= 1, got {value!r}")
        if self.num_coeffs < 3:
            raise ConfigError(f"ScorerConfig.num_coeffs must be >= 3, got {self.num_coeffs!r}")
        if self.d_model % self.num_heads:
            raise ConfigError(f"ScorerConfig.d_model={self.d_model} must be divisible by num_heads={self.num_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"ScorerConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not self.min_std > 0:
            raise ConfigError(f"ScorerConfig.min_std must be positive, got {self.min_std!r}")
        if not self.horizon > 0:
            raise ConfigError(f"ScorerConfig.horizon must be positive, got {self.horizon!r}")


class TrajectoryEncoder(nn.Module):
    """Normalised candidates (B, K, C, n+1), C = 2 or 4 channels -> tokens (B, K, D): 1D convs over the control
    points, mean pool, MLP."""

    def __init__(self, config: ScorerConfig):
        super().__init__()
        layers: list[nn.Module] = []
        width = 4 if config.relative_to_velocity else 2
        for _ in range(config.traj_layers):
            layers += [nn.Conv1d(width, config.traj_channels, kernel_size=3, padding=1), nn.ReLU()]
            width = config.traj_channels
        self.convs = nn.Sequential(*layers)
        self.head = mlp([config.traj_channels, config.d_model, config.d_model])

    def forward(self, xi: torch.Tensor) -> torch.Tensor:
        features = self.convs(xi.flatten(0, 1))  # (B*K, C, n+1)
        return self.head(features.mean(dim=-1)).unflatten(0, xi.shape[:2])  # (B, K, D)


HISTORY_SHAPES = {"past": "(B, H, 2)", "past_mask": "(B, H)", "peds_past": "(B, M, H, 2)", "peds_past_mask": "(B, M, H)"}
"""the history batch: the ego's positions at `past_times` ago and those of the rows of `inputs["peds"]`, metres, the
present ego frame, with masks (True = known); H = len(past_times), M the observation's pedestrian slots"""
PAST_LENGTH = 2.5
"""m, the length that scales past positions (about 2.5 s of walking at 1 m/s)"""
PED_LENGTH = 5.0
"""m, the length that scales the pedestrians' present positions in the history encoder"""


class HistoryEncoder(nn.Module):
    """The recent past -> two tokens (B, 2, D): the ego's own path, and its neighbours' (mean over real rows).

    Each past position p(t) enters as p / PAST_LENGTH, its departure from constant velocity p + v t (where it
    would be had it kept today's velocity v: what the present observation cannot tell), and its mask; unknown
    positions enter as zeros. A pedestrian's past is taken relative to where it is now, beside its present
    position and velocity."""

    def __init__(self, config: ScorerConfig):
        super().__init__()
        h, d = len(config.past_times), config.d_model
        self.register_buffer("times", torch.tensor(config.past_times), persistent=False)  # (H,)
        self.ego = mlp([5 * h, d, d])
        self.peds = mlp([4 + 5 * h, d, d])

    def _features(self, past: torch.Tensor, mask: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """past (..., H, 2) relative to the present position, mask (..., H), velocity (..., 2) -> (..., 5 H)."""
        departure = past + velocity[..., None, :] * self.times[:, None]  # (..., H, 2)
        f = torch.cat([past / PAST_LENGTH, departure, mask[..., None].to(past.dtype)], dim=-1)  # (..., H, 5)
        return torch.where(mask[..., None], f, 0.0).flatten(-2)

    def forward(self, history: dict[str, torch.Tensor], velocity: torch.Tensor, peds: torch.Tensor,
                peds_mask: torch.Tensor) -> torch.Tensor:
        """history (`HISTORY_SHAPES`), velocity (B, 2), peds (B, M, 4), peds_mask (B, M) -> (B, 2, D)."""
        ego = self.ego(self._features(history["past"], history["past_mask"], velocity))  # (B, D)
        rel = history["peds_past"] - peds[..., None, :2]  # (B, M, H, 2)
        mask = history["peds_past_mask"] & peds_mask[..., None]  # (B, M, H)
        rows = self.peds(torch.cat([peds[..., :2] / PED_LENGTH, peds[..., 2:],
                                    self._features(rel, mask, peds[..., 2:])], dim=-1))  # (B, M, D)
        weight = peds_mask.to(rows.dtype)[..., None]  # (B, M, 1)
        pooled = (rows * weight).sum(dim=1) / weight.sum(dim=1).clamp(min=1.0)  # (B, D), zero with no pedestrian
        return torch.stack([ego, pooled], dim=1)


def check_history(history: dict[str, torch.Tensor] | None, b: int, h: int, m: int) -> None:
    """Raise CrowdFMError unless `history` holds the `HISTORY_SHAPES` arrays for B = b, H = h, M = m."""
    if history is None:
        raise CrowdFMError("this scorer was built with history=True: pass the history batch "
                           f"({', '.join(f'{k} {v}' for k, v in HISTORY_SHAPES.items())})")
    want = {"past": (b, h, 2), "past_mask": (b, h), "peds_past": (b, m, h, 2), "peds_past_mask": (b, m, h)}
    for key, shape in want.items():
        if key not in history:
            raise CrowdFMError(f"history is missing {key!r} (has {sorted(history)})")
        if tuple(history[key].shape) != shape:
            raise CrowdFMError(f"history[{key!r}] must have shape {shape}, got {tuple(history[key].shape)}")
        if key.endswith("mask") and history[key].dtype != torch.bool:
            raise CrowdFMError(f"history[{key!r}] must be bool, got {history[key].dtype}")
        if not key.endswith("mask") and not bool(torch.isfinite(history[key]).all()):
            raise CrowdFMError(f"history[{key!r}] holds non-finite values")


class Scorer(nn.Module):
    """Candidates + observation -> one logit per candidate (see the module docstring)."""

    def __init__(self, config: ScorerConfig | None = None):
        super().__init__()
        self.config = config or ScorerConfig()
        cfg, d = self.config, self.config.d_model
        self.normalizer = Normalizer(cfg.num_coeffs, cfg.min_std)
        self.encoder = ContextEncoder(cfg.encoder)
        self.context_proj = nn.Identity() if cfg.encoder.d_model == d else nn.Linear(cfg.encoder.d_model, d)
        self.trajectory = TrajectoryEncoder(cfg)
        self.history = HistoryEncoder(cfg) if cfg.history else None
        # row 0: trajectory tokens; rows 1..T: the context tokens in the encoder's order (then the 2 history tokens)
        self.modality = nn.Parameter(0.02 * torch.randn(1 + cfg.encoder.num_tokens + 2 * cfg.history, d))
        self.fusion = transformer(d, cfg.num_heads, cfg.num_layers, cfg.ff_mult, cfg.dropout)
        self.head = mlp([d, d, 1])

    def encode(self, inputs: dict[str, torch.Tensor], history: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Raw input batch (`crowdfm.models.inputs`) -> context tokens (B, T, D) (T counts the history tokens
        when `config.history`; then `history` is required, `HISTORY_SHAPES`); normalises the inputs."""
        tokens, _ = self.encoder(self.normalizer.normalize_inputs(inputs))
        tokens = self.context_proj(tokens)  # (B, T_enc, D)
        if self.history is None:
            return tokens
        b, m = inputs["peds"].shape[:2]
        check_history(history, b, len(self.config.past_times), m)
        past = self.history(history, inputs["velocity"], inputs["peds"], inputs["peds_mask"])  # (B, 2, D)
        return torch.cat([tokens, past], dim=1)

    def score(self, candidates: torch.Tensor, context: torch.Tensor, candidates_mask: torch.Tensor | None = None,
              velocity: torch.Tensor | None = None) -> torch.Tensor:
        """candidates (B, K, 2, n+1) metres, ego frame; context tokens (B, T, D) from `encode`; candidates_mask
        (B, K) bool (True = real); velocity (B, 2) the ego's, m/s (needed when `relative_to_velocity`) -> logits
        (B, K), -inf where masked."""
        b, k = candidates.shape[:2]
        if candidates.shape[2:] != (2, self.config.num_coeffs):
            raise CrowdFMError(f"candidates must have shape (B, K, 2, {self.config.num_coeffs}), got {tuple(candidates.shape)}")
        if context.ndim != 3 or context.shape[0] != b or context.shape[1] != self.modality.shape[0] - 1:
            raise CrowdFMError(f"context must have shape ({b}, {self.modality.shape[0] - 1}, D), got {tuple(context.shape)}")
        if candidates_mask is None:
            candidates_mask = torch.ones(b, k, dtype=torch.bool, device=candidates.device)
        if candidates_mask.shape != (b, k):
            raise CrowdFMError(f"candidates_mask must have shape ({b}, {k}), got {tuple(candidates_mask.shape)}")
        empty = ~candidates_mask.any(dim=1)
        if empty.any():
            raise CrowdFMError(f"candidates_mask rows {empty.nonzero().flatten().tolist()[:5]} have no real candidate")
        # zero the padded candidates, so that a NaN there cannot leak through 0-weight attention
        xi = torch.where(candidates_mask[..., None, None], candidates, 0.0)
        z = self.normalizer.normalize_xi(xi)  # (B, K, 2, n+1)
        if self.config.relative_to_velocity:
            if velocity is None or velocity.shape != (b, 2):
                raise CrowdFMError(f"relative_to_velocity: velocity must have shape ({b}, 2), got "
                                   f"{None if velocity is None else tuple(velocity.shape)}")
            cv = constant_velocity_xi(velocity.to(xi.dtype), self.config.num_coeffs, self.config.horizon)  # (B, 2, n+1)
            z = torch.cat([z, z - self.normalizer.normalize_xi(cv[:, None])], dim=2)  # (B, K, 4, n+1): (xi - cv) / std
        traj = self.trajectory(z) + self.modality[0]  # (B, K, D)
        ctx = context + self.modality[1:]  # (B, T, D)
        ignore = torch.cat([~candidates_mask, torch.zeros(b, ctx.shape[1], dtype=torch.bool, device=ctx.device)], 1)
        ignore = None if bool(candidates_mask.all()) else ignore  # no padding: let torch take its fused path
        out = self.fusion(torch.cat([traj, ctx], dim=1), src_key_padding_mask=ignore)  # (B, K+T, D)
        logits = self.head(out[:, :k]).squeeze(-1)  # (B, K)
        return logits.masked_fill(~candidates_mask, float("-inf"))

    def forward(self, inputs: dict[str, torch.Tensor], candidates: torch.Tensor,
                candidates_mask: torch.Tensor | None = None,
                history: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Raw input batch, candidates (B, K, 2, n+1), mask (B, K) (, history: `HISTORY_SHAPES`, with
        `config.history`) -> logits (B, K)."""
        return self.score(candidates, self.encode(inputs, history), candidates_mask, inputs["velocity"])


def constant_velocity_xi(velocity: torch.Tensor, num_coeffs: int, horizon: float) -> torch.Tensor:
    """Bernstein coefficients (B, 2, n+1) of the constant-velocity path p(t) = v t over [0, horizon], velocity
    (B, 2): p is linear in tau = t / T, and a line's Bernstein coefficients are equally spaced, c_i = v T i / n."""
    ramp = torch.linspace(0.0, horizon, num_coeffs, dtype=velocity.dtype, device=velocity.device)  # (n+1,)
    return velocity[:, :, None] * ramp


def path_distance(paths: torch.Tensor, expert_path: torch.Tensor,
                  candidates_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Each candidate's distance to the expert, mean_t ||P_k(t) - P_expert(t)||_2 (the HLP of choosing it):
    paths (B, K, N, 2), expert_path (B, N, 2), candidates_mask (B, K) -> (B, K) in the inputs' length unit
    (a `CandidateSet`'s are scaled: divide by its `scale` for metres), +inf on padded candidates."""
    if paths.ndim != 4 or expert_path.shape != (paths.shape[0], *paths.shape[2:]):
        raise CrowdFMError(f"candidate_paths (B, K, N, 2) and expert_path (B, N, 2) disagree: "
                           f"{tuple(paths.shape)} vs {tuple(expert_path.shape)}")
    dist = mean_waypoint_distance(paths, expert_path[:, None])  # (B, K)
    return dist if candidates_mask is None else dist.masked_fill(~candidates_mask, float("inf"))


def closest_candidate(candidate_paths: torch.Tensor, expert_path: torch.Tensor,
                      candidates_mask: torch.Tensor | None = None) -> torch.Tensor:
    """The label j = argmin_k `path_distance` among the real candidates.

    candidate_paths (B, K, N, 2), expert_path (B, N, 2), candidates_mask (B, K) -> (B,) long.
    """
    return path_distance(candidate_paths, expert_path, candidates_mask).argmin(dim=1)


def scorer_loss(logits: torch.Tensor, candidate_paths: torch.Tensor, expert_path: torch.Tensor,
                optimizer_cost: torch.Tensor, lam: float, candidates_mask: torch.Tensor | None = None,
                temperature: float = 0.0) -> torch.Tensor:
    """Cross-entropy to the candidate closest to the expert + lam * mean expected optimizer cost.

    logits (B, K), candidate_paths (B, K, N, 2), expert_path (B, N, 2), optimizer_cost (B, K) (the projection
    residuals), candidates_mask (B, K) -> scalar.

    temperature = 0 (the paper): the target is the one closest candidate j (`closest_candidate`). temperature
    > 0 (in the paths' length unit): a soft target q_k = softmax_k(-d_k / temperature) over the real candidates,
    d_k their path distance to the expert; its argmax is still j. Many of K candidates are almost as close as j,
    and a hard label calls them all equally wrong; the soft one ranks them by how close they are.

    The paper writes "+ lambda * mean(cost_optimizer)". Taken literally that term is a constant of the
    candidates and has no gradient with respect to the scorer. We use its expectation under the scorer's
    choice distribution, sum_k softmax(logits)_k * cost_k, whose gradient p_k (cost_k - E[cost]) lowers the
    logits of candidates costlier than average: it regularises the choice towards low-cost candidates.
    """
    if logits.shape != candidate_paths.shape[:2] or optimizer_cost.shape != logits.shape:
        raise CrowdFMError(f"logits {tuple(logits.shape)}, candidate_paths {tuple(candidate_paths.shape)} and "
                           f"optimizer_cost {tuple(optimizer_cost.shape)} must agree on (B, K)")
    if not temperature >= 0:
        raise CrowdFMError(f"temperature must be >= 0, got {temperature!r}")
    cost = optimizer_cost if candidates_mask is None else torch.where(candidates_mask, optimizer_cost, 0.0)
    expected_cost = (logits.softmax(dim=1) * cost).sum(dim=1)  # (B,)
    dist = path_distance(candidate_paths, expert_path, candidates_mask)  # (B, K), inf on padding
    if temperature == 0:
        return F.cross_entropy(logits, dist.argmin(dim=1)) + lam * expected_cost.mean()  # the closest candidate
    target = (-dist / temperature).softmax(dim=1)  # (B, K), 0 on padding
    log_p = logits.log_softmax(dim=1)
    cross = -torch.where(target > 0, target * log_p, 0.0).sum(dim=1)  # padding: 0 * -inf left out
    return cross.mean() + lam * expected_cost.mean()
