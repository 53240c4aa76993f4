"""The conditional flow-matching model, its loss and its (guided) sampler (paper III-B, III-C, III-D.1).

    model = FlowModel(FlowModelConfig())
    loss = cfm_loss(model, batch, generator)                  # batch: inputs + "xi" (B, 2, 11) in metres
    context = model.encode(observation_batch([obs]))          # once per planning cycle
    coeffs = sample(model, context, 64, steps=5, generator=g, guidance=guidance)   # (B, 64, 2, 11) metres
    coeffs = sample(model, context, 64, steps=2, solver="heun", ...)                  # another ODE solver

`guidance` is any callable (z, normalizer, K) -> correction of the velocity in normalised space; the planner's
collision guidance is `crowdfm.planning.guidance.CollisionGuidance` (the model knows nothing of obstacles).

Conventions: flow time tau = 0 is noise, tau = 1 is data; the flow runs in the normalised xi space of the
model's `Normalizer`; `sample` returns de-normalised Bernstein coefficients (ego frame, metres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.encoders import ContextEncoder, EncoderConfig
from crowdfm.models.normalizer import Normalizer
from crowdfm.models.unet import ConditionalUNet1D, UNetConfig

COUPLINGS = ("independent", "ot")

Guidance = Callable[[torch.Tensor, Normalizer, int], torch.Tensor]
"""A sampler correction: (z (B*K, 2, n+1) normalised, the model's normaliser, K) -> the term subtracted from the
velocity, e.g. lambda * grad_z L_collision"""


@dataclass
class FlowModelConfig:
    """The whole flow model: context encoder, vector-field U-Net and trajectory size."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """the multi-modal context encoder"""
    unet: UNetConfig = field(default_factory=UNetConfig)
    """the vector-field U-Net"""
    num_coeffs: int = 11
    """Bernstein coefficients per axis (order + 1)"""
    min_std: float = 1e-3
    """floor of the normaliser's standard deviations"""

    def __post_init__(self):
        if isinstance(self.encoder, dict):
            self.encoder = _from_dict(EncoderConfig, self.encoder, "encoder")
        if isinstance(self.unet, dict):
            self.unet = _from_dict(UNetConfig, self.unet, "unet")
        if not (isinstance(self.num_coeffs, int) and self.num_coeffs >= 3):
            raise ConfigError(f"FlowModelConfig.num_coeffs must be an integer >= 3, got {self.num_coeffs!r}")
        if not self.min_std > 0:
            raise ConfigError(f"FlowModelConfig.min_std must be positive, got {self.min_std!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["unet"]["channels"] = list(self.unet.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FlowModelConfig":
        return _from_dict(cls, d, "FlowModelConfig")


def _from_dict(cls, d: dict, where: str):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{where} has unknown fields {unknown} (known: {sorted(known)})")
    return cls(**d)


@dataclass
class Context:
    """The encoded observation, shared by every draw of one planning cycle."""

    tokens: torch.Tensor
    """(B, T, D) fused context tokens"""
    pooled: torch.Tensor
    """(B, D) their mean"""


class FlowModel(nn.Module):
    """Normaliser + context encoder + U-Net; `velocity` is v_theta(xi_tau, tau, C) in normalised xi space."""

    def __init__(self, config: FlowModelConfig | None = None):
        super().__init__()
        self.config = config or FlowModelConfig()
        self.normalizer = Normalizer(self.config.num_coeffs, self.config.min_std)
        self.encoder = ContextEncoder(self.config.encoder)
        self.unet = ConditionalUNet1D(self.config.unet, self.config.encoder.d_model)

    def encode(self, inputs: dict[str, torch.Tensor]) -> Context:
        """Raw input batch (`crowdfm.models.inputs`) -> Context; normalises the inputs first."""
        tokens, pooled = self.encoder(self.normalizer.normalize_inputs(inputs))
        return Context(tokens, pooled)

    def velocity(self, xi_tau: torch.Tensor, tau: torch.Tensor | float, context: Context) -> torch.Tensor:
        """xi_tau (B * K, 2, n+1) normalised, tau (B,) or scalar, context of batch B -> v (B * K, 2, n+1).

        Rows b*K .. b*K+K-1 of xi_tau are K draws for context row b (K = 1 in training)."""
        tokens = context.tokens if self.config.unet.cross_attention else None
        return self.unet(xi_tau, tau, context.pooled, tokens)


# ---------------------------------------------------------------------------------------------- loss
def conditional_path(xi0: torch.Tensor, xi1: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The straight path between noise xi0 and data xi1 (B, ...) at tau (B,):
    xi_tau = (1 - tau) xi0 + tau xi1 and its velocity u = xi1 - xi0."""
    t = tau.reshape(-1, *([1] * (xi1.ndim - 1)))
    return (1 - t) * xi0 + t * xi1, xi1 - xi0


def ot_permutation(xi0: torch.Tensor, xi1: torch.Tensor) -> torch.Tensor:
    """Minibatch optimal transport: perm (B,) minimising sum_i ||xi0[perm[i]] - xi1[i]||^2 (exact, Hungarian)."""
    cost = torch.cdist(xi1.flatten(1).double(), xi0.flatten(1).double()) ** 2  # (B, B) data x noise
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    perm = np.empty_like(cols)
    perm[rows] = cols
    return torch.as_tensor(perm, device=xi0.device)


def cfm_loss(model: FlowModel, batch: dict[str, torch.Tensor], generator: torch.Generator, coupling: str = "independent") -> torch.Tensor:
    """The CFM loss mean_b ||v(xi_tau, tau, C_b) - (xi1_b - xi0_b)||^2 / (2 (n+1)) in normalised xi space.

    batch holds the model inputs and "xi" (B, 2, n+1), the expert coefficients in metres. Draws, in this
    order from `generator`: xi0 ~ N(0, I) (B, 2, n+1), then tau ~ U(0, 1) (B,). coupling "ot" re-pairs
    the NOISE with the data by minibatch optimal transport; each data sample keeps its own context.
    """
    if coupling not in COUPLINGS:
        raise ConfigError(f"coupling must be one of {COUPLINGS}, got {coupling!r}")
    xi1 = model.normalizer.normalize_xi(batch["xi"])  # (B, 2, n+1)
    xi0 = torch.randn(xi1.shape, generator=generator, dtype=xi1.dtype, device=xi1.device)
    tau = torch.rand(xi1.shape[0], generator=generator, dtype=xi1.dtype, device=xi1.device)
    if coupling == "ot":
        xi0 = xi0[ot_permutation(xi0, xi1)]
    xi_tau, target = conditional_path(xi0, xi1, tau)
    return (model.velocity(xi_tau, tau, model.encode(batch)) - target).pow(2).mean()


def reflow_loss(model: FlowModel, teacher: FlowModel, batch: dict[str, torch.Tensor], generator: torch.Generator,
                teacher_steps: int) -> torch.Tensor:
    """The reflow (rectified-flow distillation) loss: the CFM loss on the straight path from a noise draw xi0 to
    xi1 = where `teacher` carries xi0 in `teacher_steps` Euler steps (no guidance), for the same context.

    The pairs (xi0, xi1) are the teacher's own noise -> sample map, so a model trained on them learns paths that
    are straight by construction and needs fewer integration steps for the same samples (Liu et al. 2023,
    "Flow straight and fast"). batch holds the model inputs ("xi" is not used). Draws, in this order from
    `generator`: xi0 ~ N(0, I) (B, 2, n+1), then tau ~ U(0, 1) (B,). Both models must share the normaliser.
    """
    with torch.no_grad():
        context = teacher.encode(batch)
        xi0 = draw_noise(model, context.pooled.shape[0], generator)  # (B, 2, n+1) normalised
        xi1 = sample(teacher, context, 1, steps=teacher_steps, generator=generator, noise=xi0)[:, 0]  # metres
        xi1 = model.normalizer.normalize_xi(xi1)  # (B, 2, n+1)
    tau = torch.rand(xi1.shape[0], generator=generator, dtype=xi1.dtype, device=xi1.device)
    xi_tau, target = conditional_path(xi0, xi1, tau)
    return (model.velocity(xi_tau, tau, model.encode(batch)) - target).pow(2).mean()


# ---------------------------------------------------------------------------------------------- sampling
SOLVERS = ("euler", "midpoint", "heun", "ab2")
"""ODE solvers of `sample`: Euler (1 network evaluation a step, the trained default), explicit midpoint and Heun
(2nd order, 2 evaluations a step), two-step Adams-Bashforth (2nd order from the second step on, 1 evaluation a
step: it reuses the previous step's velocity; its first step is Euler)"""
SCHEDULES = ("uniform", "late", "early")
"""time grids over [0, 1] of `sample`: "uniform" tau_i = i / S; "late" tau_i = 1 - (1 - i / S)^2 (short steps near
the data end tau = 1); "early" tau_i = (i / S)^2 (short steps near the noise end)"""

GUIDE_AT = ("current", "endpoint")
"""where `sample` evaluates the guidance: at the current z, or at the field's predicted endpoint"""

VelocityField = Callable[[torch.Tensor, float, Context], torch.Tensor]
"""the vector field (xi_tau (B * K, 2, n+1) normalised, tau, context) -> v; `FlowModel.velocity` or a frozen copy
of it (`crowdfm.models.frozen.FrozenField`)"""


def time_grid(steps: int, schedule: str = "uniform") -> list[float]:
    """The S + 1 times 0 = tau_0 < ... < tau_S = 1 of `schedule` (see SCHEDULES). "uniform" is i * (1 / S), the
    products the Euler sampler has always used (so its samples stay bit for bit the same)."""
    if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
        raise ConfigError(f"steps must be a positive integer, got {steps!r}")
    if schedule not in SCHEDULES:
        raise ConfigError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    u = [i * (1.0 / steps) for i in range(steps)] + [1.0]
    if schedule == "late":
        return [1.0 - (1.0 - x) ** 2 for x in u]
    if schedule == "early":
        return [x * x for x in u]
    return u


def evaluations(solver: str, steps: int) -> int:
    """Network evaluations of one `sample` call: the cost of a solver and step count."""
    if solver not in SOLVERS:
        raise ConfigError(f"solver must be one of {SOLVERS}, got {solver!r}")
    return 2 * steps if solver in ("midpoint", "heun") else steps


def draw_noise(model: FlowModel, rows: int, generator: torch.Generator) -> torch.Tensor:
    """z at tau = 0 for `rows` = B * K draws, (rows, 2, n+1) ~ N(0, I): what `sample` draws from `generator`."""
    mean = model.normalizer.xi_mean
    return torch.randn((rows, *mean.shape), generator=generator, dtype=mean.dtype, device=mean.device)


@torch.no_grad()
def sample(
    model: FlowModel,
    context: Context,
    num_samples: int,
    *,
    steps: int = 5,
    generator: torch.Generator,
    guidance: Guidance | None = None,
    solver: str = "euler",
    schedule: str = "uniform",
    velocity: VelocityField | None = None,
    noise: torch.Tensor | None = None,
    guide_at: str = "current",
) -> torch.Tensor:
    """K = num_samples trajectories per context row by integrating dz/dtau = f(z, tau) = v(z, tau, C)
    [- guidance(y, normalizer, K)] from tau = 0 (z ~ N(0, I)) to tau = 1 with `solver` over the `steps` intervals
    of the `schedule` time grid (`evaluations(solver, steps)` network calls); returns (B, K, 2, n+1) metres.
    The guidance is part of f, so it is evaluated wherever the field is, at y = z (`guide_at="current"`, the
    paper's) or at y = z + (1 - tau) v, the sample the field predicts at tau = 1 (`"endpoint"`; its gradient is
    used as it is, not carried back through the network). At tau = 0 z is noise, so "current" pushes by the
    collision cost of random trajectories; with few steps those pushes scatter the samples, "endpoint" guides
    the trajectory each draw is heading for (exact for a straight, reflowed field).

    The context (batch B) is encoded once by the caller and shared by the K draws. `velocity` (default
    `model.velocity`) computes v; `noise` (B * K, 2, n+1), when given, is z at tau = 0 instead of a draw from
    `generator` (`draw_noise` makes the same draw: a caller can split the K draws into parts and integrate each
    on its own). The model's mode (train/eval) is left as the caller set it.
    """
    if not (isinstance(num_samples, int) and num_samples >= 1):
        raise ConfigError(f"num_samples must be a positive integer, got {num_samples!r}")
    if guide_at not in GUIDE_AT:
        raise ConfigError(f"guide_at must be one of {', '.join(GUIDE_AT)}, got {guide_at!r}")
    grid = time_grid(steps, schedule)
    evaluations(solver, steps)  # checks the solver's name
    velocity = model.velocity if velocity is None else velocity
    batch = context.pooled.shape[0]
    if noise is None:
        z = draw_noise(model, batch * num_samples, generator)
    elif noise.shape != (batch * num_samples, *model.normalizer.xi_mean.shape):
        raise ConfigError(f"noise must have shape ({batch * num_samples}, {', '.join(map(str, model.normalizer.xi_mean.shape))})"
                          f" for {batch} context rows x {num_samples} draws, got {tuple(noise.shape)}")
    else:
        z = noise

    def f(z: torch.Tensor, tau: float) -> torch.Tensor:
        v = velocity(z, tau, context)
        if guidance is None:
            return v
        y = z if guide_at == "current" else z + (1.0 - tau) * v  # (B * K, 2, n+1) normalised
        return v - guidance(y, model.normalizer, num_samples)

    previous = None  # (h, f) of the previous step, for ab2
    for s in range(steps):
        t = grid[s]
        h = 1.0 / steps if schedule == "uniform" else grid[s + 1] - t
        k1 = f(z, t)
        if solver == "euler" or (solver == "ab2" and previous is None):
            z = z + h * k1
        elif solver == "ab2":  # variable-step Adams-Bashforth 2: extrapolate f linearly from the last two steps
            h0, k0 = previous
            z = z + h * ((1 + h / (2 * h0)) * k1 - (h / (2 * h0)) * k0)
        elif solver == "midpoint":
            z = z + h * f(z + (0.5 * h) * k1, t + 0.5 * h)
        else:  # heun: the trapezoid of the slopes at both ends of the step
            k2 = f(z + h * k1, t + h)
            z = z + (0.5 * h) * (k1 + k2)
        previous = (h, k1)
    return model.normalizer.denormalize_xi(z).unflatten(0, (batch, num_samples))
