"""The conditional flow-matching model, its loss and its (guided) sampler (paper III-B, III-C, III-D.1).

    model = FlowModel(FlowModelConfig())
    loss = cfm_loss(model, batch, generator)                  # batch: inputs + "xi" (B, 2, 11) in metres
    context = model.encode(observation_batch([obs]))          # once per planning cycle
    guidance = CollisionGuidance(GuidanceConfig(scale=100.0), inputs)   # raw inputs: the obstacles
    coeffs = sample(model, context, 64, steps=5, generator=g, guidance=guidance)   # (B, 64, 2, 11) metres

Conventions: flow time tau = 0 is noise, tau = 1 is data; the flow runs in the normalised xi space of the
model's `Normalizer`; `sample` returns de-normalised Bernstein coefficients (ego frame, metres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.encoders import ContextEncoder, EncoderConfig
from crowdfm.models.normalizer import Normalizer
from crowdfm.models.unet import ConditionalUNet1D, UNetConfig
from crowdfm.planning.costs import guidance_cost
from crowdfm.planning.obstacles import predict
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

COUPLINGS = ("independent", "ot")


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


# ---------------------------------------------------------------------------------------------- guidance
@dataclass
class GuidanceConfig:
    """Inference-time collision-cost guidance: each Euler step adds -scale * grad L_collision."""

    scale: float = 100.0
    """lambda, the guidance strength (0 turns guidance off). L is a mean over N waypoints (m^2) and its
    gradient is taken in normalised xi, so useful values are ~10-1000 (a unit test sees 300 halve L)"""
    d_safe: float = 0.6
    """safety distance d_safe in metres of the hinge max(0, d_safe^2 - min_m ||p_k - o_m||^2)"""
    max_points: int = 100
    """use only the first (nearest) this many point-cloud slots; the cost grows linearly with it"""

    def __post_init__(self):
        if not (np.isfinite(self.scale) and self.scale >= 0):
            raise ConfigError(f"GuidanceConfig.scale must be finite and >= 0, got {self.scale!r}")
        if not (np.isfinite(self.d_safe) and self.d_safe > 0):
            raise ConfigError(f"GuidanceConfig.d_safe must be a positive distance, got {self.d_safe!r}")
        if not (isinstance(self.max_points, int) and self.max_points >= 0):
            raise ConfigError(f"GuidanceConfig.max_points must be an integer >= 0, got {self.max_points!r}")


class CollisionGuidance:
    """L_collision of candidates against the obstacles of one raw input batch, and its gradient.

    Obstacles (ego frame): the static points (B, P, 2) standing still and the pedestrians (B, M, 4) at
    constant velocity, o_m(t_k) = p_m + v_m t_k, over the basis times; the hinge itself is
    `crowdfm.planning.costs.guidance_cost`.
    """

    def __init__(self, config: GuidanceConfig, inputs: dict[str, torch.Tensor], basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = config
        self.basis = basis
        points = inputs["points"][:, : config.max_points]  # (B, P, 2), nearest first
        states = torch.cat([torch.cat([points, torch.zeros_like(points)], dim=-1), inputs["peds"]], dim=1)  # (B, O, 4)
        times = torch.as_tensor(basis.times, dtype=points.dtype, device=points.device)
        self.obstacles = predict(states, times)  # (B, O, N, 2)
        self.mask = torch.cat([inputs["points_mask"][:, : config.max_points], inputs["peds_mask"]], dim=1)  # (B, O)
        # For `gradient`: x/y leading and contiguous (CPU elementwise work is slow over a trailing axis of 2);
        # with one observation (a planning cycle) only the active slots are kept, else masked ones are at inf.
        if self.mask.shape[0] == 1:
            active = self.obstacles[:, self.mask[0]]  # (1, O_active, N, 2)
            self._obstacles_xy = active.permute(3, 0, 1, 2)[:, :, None].contiguous()  # (2, 1, 1, O', N)
            self._masked = None
        else:
            self._obstacles_xy = self.obstacles.permute(3, 0, 1, 2)[:, :, None].contiguous()  # (2, B, 1, O, N)
            self._masked = ~self.mask[:, None, :, None]  # (B, 1, O, 1)

    def cost(self, coeffs: torch.Tensor) -> torch.Tensor:
        """coeffs (B, K, 2, n+1) in metres -> L_collision (B, K)."""
        batch, draws = coeffs.shape[:2]
        if batch != self.mask.shape[0]:
            raise ConfigError(f"guidance obstacles have batch {self.mask.shape[0]}, the candidates {batch}")
        positions = self.basis.positions_torch(coeffs).flatten(0, 1).contiguous()  # (B * K, N, 2); einsum leaves odd strides
        obstacles, mask = self.obstacles, self.mask
        if batch > 1:
            obstacles, mask = obstacles.repeat_interleave(draws, dim=0), mask.repeat_interleave(draws, dim=0)
        return guidance_cost(positions, obstacles, mask, self.config.d_safe).unflatten(0, (batch, draws))

    def gradient(self, z: torch.Tensor, normalizer: Normalizer, num_samples: int) -> torch.Tensor:
        """d/dz of sum L_collision(denormalise(z)) for normalised z (B * K, 2, n+1) -> (B * K, 2, n+1).

        Closed form (half the time of autograd through `cost`; `gradient_autograd` is the reference the tests
        compare it with): dL/dp_k = -(2/N)(p_k - o_nearest(k)) where the hinge is active, else 0; then through the
        Bernstein matrix to the coefficients and through the normaliser to z."""
        P = self.basis.torch_matrices(z.dtype, z.device)[0]  # (N, n+1)
        coeffs = normalizer.denormalize_xi(z)  # (B*K, 2, n+1)
        batch, N = self.mask.shape[0], P.shape[0]
        pos = (coeffs @ P.T).transpose(0, 1).reshape(2, batch, num_samples, N)  # (2, B, K, N)
        if self._obstacles_xy.shape[3] == 0:  # no active obstacle: no hinge
            return torch.zeros_like(z)
        diff = pos[:, :, :, None, :] - self._obstacles_xy  # (2, B, K, O, N)
        d2 = torch.square(diff[0]).addcmul_(diff[1], diff[1])  # (B, K, O, N)
        if self._masked is not None:
            d2.masked_fill_(self._masked, float("inf"))
        nearest, idx = d2.min(dim=2)  # (B, K, N)
        g = diff.gather(3, idx[None, :, :, None].expand(2, -1, -1, -1, -1)).squeeze(3)  # (2, B, K, N) p - o_nearest
        weight = (nearest < self.config.d_safe**2).to(z.dtype) * (-2.0 / N)  # (B, K, N)
        grad_c = ((g * weight).reshape(2, -1, N) @ P).transpose(0, 1)  # (B*K, 2, n+1)
        return grad_c * normalizer.xi_std

    def gradient_autograd(self, z: torch.Tensor, normalizer: Normalizer, num_samples: int) -> torch.Tensor:
        """The same gradient by autograd through `cost` (the reference for `gradient`)."""
        with torch.enable_grad():
            z = z.detach().requires_grad_(True)
            coeffs = normalizer.denormalize_xi(z).unflatten(0, (-1, num_samples))  # (B, K, 2, n+1)
            (grad,) = torch.autograd.grad(self.cost(coeffs).sum(), z)
        return grad


# ---------------------------------------------------------------------------------------------- sampling
@torch.no_grad()
def sample(
    model: FlowModel,
    context: Context,
    num_samples: int,
    *,
    steps: int = 5,
    generator: torch.Generator,
    guidance: CollisionGuidance | None = None,
) -> torch.Tensor:
    """K = num_samples trajectories per context row by Euler integration of dz/dtau = v(z, tau, C)
    [- lambda grad_z L_collision] from tau = 0 (z ~ N(0, I)) to tau = 1; returns (B, K, 2, n+1) metres.

    The context (batch B) is encoded once by the caller and shared by the K draws. The model's mode
    (train/eval) is left as the caller set it.
    """
    if not (isinstance(num_samples, int) and num_samples >= 1):
        raise ConfigError(f"num_samples must be a positive integer, got {num_samples!r}")
    if not (isinstance(steps, int) and steps >= 1):
        raise ConfigError(f"steps must be a positive integer, got {steps!r}")
    batch = context.pooled.shape[0]
    mean = model.normalizer.xi_mean
    z = torch.randn((batch * num_samples, *mean.shape), generator=generator, dtype=mean.dtype, device=mean.device)
    guided = guidance is not None and guidance.config.scale > 0
    dt = 1.0 / steps
    for s in range(steps):
        v = model.velocity(z, s * dt, context)
        if guided:
            v = v - guidance.config.scale * guidance.gradient(z, model.normalizer, num_samples)
        z = z + dt * v
    return model.normalizer.denormalize_xi(z).unflatten(0, (batch, num_samples))
