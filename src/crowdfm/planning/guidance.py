"""Inference-time collision-cost guidance of the flow sampler (paper III-D.1): each Euler step of
`crowdfm.models.flow.sample` subtracts lambda * grad_z L_collision from the model's velocity.

    guidance = CollisionGuidance(GuidanceConfig(scale=100.0), obstacles, distance)   # obstacles: ObstacleSet
    coeffs = sample(model, context, 64, steps=5, generator=g, guidance=guidance)

L_collision = mean over the N waypoints of max_m max(0, d_m^2 - ||p_k - o_m(t_k)||^2), over the active obstacle
slots m, with d_m the centre distance the safety model asks of guidance for that slot (`SafetyModel.distance(...,
"guidance", robot)`): points stand still, pedestrians move at constant velocity. With one distance for every slot
this is the paper's max(0, d_safe^2 - min_m ||p_k - o_m||^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from crowdfm.errors import ConfigError
from crowdfm.models.flow import GUIDE_AT
from crowdfm.models.normalizer import Normalizer
from crowdfm.planning.kernels import hinge_offsets
from crowdfm.planning.obstacles import ObstacleSet, predict
from crowdfm.planning.selection import sq_dist
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis


@dataclass(frozen=True)
class GuidanceConfig:
    """The guidance's strength and how many points it looks at (its distances come from the safety model)."""

    scale: float = 100.0
    """lambda, the guidance strength (0 turns guidance off). L is a mean over N waypoints (m^2) and its
    gradient is taken in normalised xi, so useful values are ~10-1000 (a unit test sees 300 halve L)"""
    max_points: int = 100
    """use only the nearest this many point-cloud slots; the cost grows linearly with it"""
    at: str = "current"
    """where the sampler evaluates it: "current" (the flow's z, the paper's) or "endpoint" (the sample the field
    predicts at tau = 1; for few-step, reflowed flows: `crowdfm.models.flow.sample`'s guide_at)"""

    def __post_init__(self):
        if isinstance(self.scale, bool) or not (isinstance(self.scale, (int, float)) and np.isfinite(self.scale)
                                                and self.scale >= 0):
            raise ConfigError(f"GuidanceConfig.scale must be finite and >= 0, got {self.scale!r}")
        if isinstance(self.max_points, bool) or not (isinstance(self.max_points, int) and self.max_points >= 0):
            raise ConfigError(f"GuidanceConfig.max_points must be an integer >= 0, got {self.max_points!r}")
        if self.at not in GUIDE_AT:
            raise ConfigError(f"GuidanceConfig.at must be one of {', '.join(GUIDE_AT)}, got {self.at!r}")


def guidance_cost(positions, obstacles_xy, mask, distance) -> torch.Tensor:
    """L_collision of positions (B, N, 2) against obstacles (B|1, O, N, 2) with mask (B|1, O) and required centre
    distances (O,) or (B|1, O): mean over waypoints of max_m max(0, d_m^2 - ||p_k - o_m||^2); 0 without obstacles.
    Returns (B,), differentiable in positions."""
    if obstacles_xy.shape[-3] == 0:
        return (positions * 0).sum(dim=(1, 2))  # zeros, still attached to the autograd graph
    d = torch.as_tensor(distance, dtype=positions.dtype, device=positions.device)
    d = (d[None] if d.ndim == 1 else d)[..., None]  # (B|1, O, 1)
    excess = (sq_dist(positions, obstacles_xy) - d * d).masked_fill(~mask[..., None], float("inf"))  # (B, O, N)
    return (-excess.amin(dim=1)).clamp(min=0.0).mean(dim=1)


class CollisionGuidance:
    """L_collision of candidates against one obstacle set (batch B, or a single set for B = 1), and its gradient
    in the flow's normalised coefficient space. Calling it gives the term the sampler subtracts."""

    def __init__(self, config: GuidanceConfig, obstacles: ObstacleSet, distance: torch.Tensor,
                 basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = config
        self.basis = basis
        states, mask = obstacles.states, obstacles.mask
        distance = torch.as_tensor(distance, dtype=states.dtype)
        if states.ndim == 2:  # one observation: batch of 1
            states, mask, distance = states[None], mask[None], distance[None]
        times = torch.as_tensor(basis.times, dtype=states.dtype, device=states.device)
        self.obstacles = predict(states, times)  # (B, O, N, 2)
        self.mask, self.distance = mask, distance.expand(mask.shape)  # (B, O, N, 2), (B, O), (B, O)
        # For `gradient`: the slots' positions (B', 2, O', N) and squared distances (B', O') as the kernel takes
        # them; with one observation (a planning cycle) only the active slots, else masked ones at -inf.
        if self.mask.shape[0] == 1:
            active = self.mask[0]
            self._obstacles_xy = self.obstacles[:, active].permute(0, 3, 1, 2).contiguous()  # (1, 2, O', N)
            self._d2 = torch.square(self.distance[:, active]).contiguous()  # (1, O')
        else:
            self._obstacles_xy = self.obstacles.permute(0, 3, 1, 2).contiguous()  # (B, 2, O, N)
            self._d2 = torch.square(self.distance).masked_fill(~self.mask, float("-inf")).contiguous()  # (B, O)

    def __call__(self, z: torch.Tensor, normalizer: Normalizer, num_samples: int) -> torch.Tensor:
        """The sampler's correction scale * dL/dz for normalised z (B * K, 2, n+1)."""
        return self.config.scale * self.gradient(z, normalizer, num_samples)

    def cost(self, coeffs: torch.Tensor) -> torch.Tensor:
        """coeffs (B, K, 2, n+1) in metres -> L_collision (B, K)."""
        batch, draws = coeffs.shape[:2]
        if batch != self.mask.shape[0]:
            raise ConfigError(f"guidance obstacles have batch {self.mask.shape[0]}, the candidates {batch}")
        positions = self.basis.positions_torch(coeffs).flatten(0, 1).contiguous()  # (B * K, N, 2)
        obstacles, mask, distance = self.obstacles, self.mask, self.distance
        if batch > 1:
            obstacles, mask, distance = (t.repeat_interleave(draws, dim=0) for t in (obstacles, mask, distance))
        return guidance_cost(positions, obstacles, mask, distance).unflatten(0, (batch, draws))

    def gradient(self, z: torch.Tensor, normalizer: Normalizer, num_samples: int) -> torch.Tensor:
        """d/dz of sum L_collision(denormalise(z)) for normalised z (B * K, 2, n+1) -> (B * K, 2, n+1).

        Closed form (`gradient_autograd` is the reference the tests compare it with): dL/dp_k = -(2/N)(p_k -
        o_m*(k)) where the hinge is active, m* the slot of largest d_m^2 - ||p_k - o_m||^2, else 0 (the offsets
        come from one fused loop, `crowdfm.planning.kernels.hinge_offsets`); then through the Bernstein matrix
        to the coefficients and through the normaliser to z."""
        P = self.basis.torch_matrices(z.dtype, z.device)[0]  # (N, n+1)
        coeffs = normalizer.denormalize_xi(z)  # (B*K, 2, n+1)
        if self._obstacles_xy.shape[2] == 0:  # no active obstacle: no hinge
            return torch.zeros_like(z)
        pos = coeffs @ P.T  # (B*K, 2, N)
        g = hinge_offsets(pos.numpy(), self._obstacles_xy.to(z.dtype).numpy(), self._d2.to(z.dtype).numpy(), num_samples)
        grad_c = torch.from_numpy(g).mul_(-2.0 / P.shape[0]) @ P  # (B*K, 2, n+1)
        return grad_c * normalizer.xi_std

    def gradient_autograd(self, z: torch.Tensor, normalizer: Normalizer, num_samples: int) -> torch.Tensor:
        """The same gradient by autograd through `cost` (the reference for `gradient`)."""
        with torch.enable_grad():
            z = z.detach().requires_grad_(True)
            coeffs = normalizer.denormalize_xi(z).unflatten(0, (-1, num_samples))  # (B, K, 2, n+1)
            (grad,) = torch.autograd.grad(self.cost(coeffs).sum(), z)
        return grad
