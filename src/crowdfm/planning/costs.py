"""Batched torch costs over candidate trajectories, shared by every planner and by the flow guidance.

Candidates are positions (B, N, 2) at the basis times (ego frame). Obstacles are given by their positions
over the same times, `obstacles_xy` (B or 1, O, N, 2) (``obstacles.predict``: points stand still, pedestrians
move at constant velocity), with a mask (B or 1, O) and body radii (O,) or (B or 1, O). Lower is better for
every cost. All functions are differentiable in `positions` (masked slots get no gradient).
"""

from __future__ import annotations

import torch


def _sq_dist(positions: torch.Tensor, obstacles_xy: torch.Tensor) -> torch.Tensor:
    """Squared distance of every waypoint to every obstacle at the same time: (B, O, N)."""
    # x and y first and contiguous: torch on CPU is slow at elementwise work over a trailing axis of size 2.
    p = positions.permute(2, 0, 1).contiguous()[:, :, None, :]  # (2, B, 1, N)
    d = p - obstacles_xy.permute(3, 0, 1, 2).contiguous()  # (2, B, O, N)
    return torch.square(d[0]).addcmul_(d[1], d[1])


def _slot_radii(radii: torch.Tensor, robot_radius: float, like: torch.Tensor) -> torch.Tensor:
    """Combined radius robot + body per slot, shaped to broadcast against (B, O, N): (B|1, O, 1)."""
    radii = torch.as_tensor(radii, dtype=like.dtype, device=like.device)
    return (robot_radius + (radii[None] if radii.ndim == 1 else radii))[..., None]


def collision_cost(positions, obstacles_xy, mask, radii, robot_radius: float) -> torch.Tensor:
    """PRIEST's obstacle cost: || max(0, f) ||_2 over every (obstacle, time), f = 1 - dist^2 / a^2 with
    a = robot_radius + body radius (f > 0 inside the circle). Returns (B,)."""
    a = _slot_radii(radii, robot_radius, positions)
    f = (1 - _sq_dist(positions, obstacles_xy) / (a * a)).clamp(min=0.0) * mask[..., None]  # (B, O, N)
    return torch.sqrt((f * f).sum(dim=(1, 2)))


def guidance_cost(positions, obstacles_xy, mask, d_safe: float) -> torch.Tensor:
    """The flow guidance's collision loss: mean over waypoints of max(0, d_safe^2 - min_m ||p_k - o_m(t_k)||^2)
    over the active obstacles m (0 where there are none). Returns (B,)."""
    if obstacles_xy.shape[-3] == 0:
        return (positions * 0).sum(dim=(1, 2))  # zeros, still attached to the autograd graph
    d2 = _sq_dist(positions, obstacles_xy).masked_fill(~mask[..., None], float("inf"))  # (B, O, N)
    nearest = d2.amin(dim=1)  # (B, N)
    return (d_safe * d_safe - nearest).clamp(min=0.0).mean(dim=1)


def min_clearance(positions, obstacles_xy, mask, radii, robot_radius: float) -> torch.Tensor:
    """Smallest distance between the robot body and any active obstacle body over the horizon:
    min over (m, k) of ||p_k - o_m(t_k)|| - robot_radius - radius_m; +inf without obstacles. Returns (B,)."""
    if obstacles_xy.shape[-3] == 0:
        return positions.new_full((positions.shape[0],), float("inf"))
    a = _slot_radii(radii, robot_radius, positions)
    gap = torch.sqrt(_sq_dist(positions, obstacles_xy)) - a  # (B, O, N)
    return gap.masked_fill(~mask[..., None], float("inf")).flatten(1).amin(dim=1)


def is_collision_free(positions, obstacles_xy, mask, radii, robot_radius: float, tolerance: float = 0.0) -> torch.Tensor:
    """True where min_clearance >= -tolerance (B,) bool."""
    return min_clearance(positions, obstacles_xy, mask, radii, robot_radius) >= -tolerance


def goal_cost(positions, target) -> torch.Tensor:
    """Distance of the end point to `target` (2,) or (B, 2): (B,)."""
    target = torch.as_tensor(target, dtype=positions.dtype, device=positions.device)
    return torch.linalg.vector_norm(positions[:, -1] - target, dim=-1)


def path_deviation(positions, path) -> torch.Tensor:
    """Mean over waypoints of the distance to the polyline `path` (R, 2) (R >= 1; R = 1 is a point): (B,)."""
    path = torch.as_tensor(path, dtype=positions.dtype, device=positions.device)
    if path.shape[0] == 1:
        return torch.linalg.vector_norm(positions - path[0], dim=-1).mean(dim=1)
    start, seg = path[:-1], path[1:] - path[:-1]  # (S, 2) each
    rel = positions[:, :, None, :] - start  # (B, N, S, 2)
    length2 = (seg * seg).sum(dim=-1).clamp(min=1e-12)  # (S,)
    u = ((rel * seg).sum(dim=-1) / length2).clamp(0.0, 1.0)  # (B, N, S) position along each segment
    gap = rel - u[..., None] * seg  # (B, N, S, 2)
    return torch.sqrt((gap * gap).sum(dim=-1)).amin(dim=2).mean(dim=1)


def smoothness_cost(accelerations) -> torch.Tensor:
    """PRIEST's smoothness: ||xddot||_2 + ||yddot||_2 over the N times, accelerations (B, N, 2): (B,)."""
    return torch.linalg.vector_norm(accelerations, dim=1).sum(dim=-1)
