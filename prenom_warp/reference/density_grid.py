"""Pure-torch twins of :mod:`prenom_warp.ops.density_grid`.

Same names and signatures as the ops, no input validation (the ops validate).
The arithmetic mirrors ``kernels/density_grid.py`` operation by operation (same
order, float32, no fused multiply-add), so forward values match the kernels bit
for bit; sums the kernels accumulate with atomics differ by summation order only.
Grid convention: docs/design.md, "Grids".
"""

from __future__ import annotations

import torch

__all__ = ["query_density_grid", "yaw_sweep_scores", "EXTENT_FLOOR"]

# Same floor as kernels/density_grid.py: a flat axis normalises to 1/2, not NaN.
EXTENT_FLOOR = 1.0e-9


def _axis_cell(x: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower vertex index (int64, clamped to R - 2) and fraction along one axis."""
    p = x * (res - 1)
    i = torch.floor(p).clamp(0, res - 2)
    return i.long(), p - i


def query_density_grid(points: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Trilinear density at points; 0 outside [0, 1]^3 and for non-finite points.

    Args:
        points: (n_points, 3) float32, normalised object frame.
        grid: (R, R, R) float32 raw densities, vertex-aligned.

    Returns:
        (n_points,) float32; differentiable w.r.t. grid (not points).
    """
    points = points.detach()
    inside = ((points >= 0) & (points <= 1)).all(dim=-1)
    # Outside points are moved to the origin before indexing (NaN has no cell).
    safe = torch.where(inside[:, None], points, torch.zeros_like(points))
    res = grid.shape[0]
    cells = [_axis_cell(safe[:, a], res) for a in range(3)]
    value = torch.zeros(points.shape[0], dtype=grid.dtype, device=grid.device)
    for a in range(2):
        for b in range(2):
            for c in range(2):
                w = _weight(cells[0][1], a) * _weight(cells[1][1], b) * _weight(cells[2][1], c)
                value = value + w * grid[cells[0][0] + a, cells[1][0] + b, cells[2][0] + c]
    return torch.where(inside, value, torch.zeros_like(value))


def _weight(f: torch.Tensor, upper: int) -> torch.Tensor:
    return f if upper == 1 else 1.0 - f


def _rotate(points: torch.Tensor, cos_yaw: torch.Tensor, sin_yaw: torch.Tensor) -> torch.Tensor:
    """(K, n_points, 3): points rotated by Rz(yaw) for each of the K yaws."""
    x, y, z = points[None, :, 0], points[None, :, 1], points[None, :, 2]
    c, s = cos_yaw[:, None], sin_yaw[:, None]
    return torch.stack([c * x - s * y, s * x + c * y, z.expand_as(c * x)], dim=-1)


def yaw_sweep_scores(points: torch.Tensor, grid: torch.Tensor, yaws: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Accumulated prior density of the cloud normalised under each candidate yaw.

    For yaw g: P_g = Rz(g) P, extents S_g = max - min per axis, normalised
    points (P_g - centre_g) / max(S_g, EXTENT_FLOOR) + 1/2, score = sum of the
    grid's trilinear density over them (paper, Eq. canonical).

    Args:
        points: (n_points, 3) float32, gravity-aligned frame (+z up), e.g. metres.
        grid: (R, R, R) float32 prior density grid.
        yaws: (K,) float32 radians.

    Returns:
        scores (K,) float32 and extents (K, 3) float32 (raw max - min, in the
        points' units; zeros when there are no points). No gradient.
    """
    n_yaws = yaws.shape[0]
    if points.shape[0] == 0:
        zeros = torch.zeros(n_yaws, dtype=torch.float32, device=points.device)
        return zeros, torch.zeros(n_yaws, 3, dtype=torch.float32, device=points.device)
    with torch.no_grad():
        rotated = _rotate(points, torch.cos(yaws), torch.sin(yaws))
        lo = rotated.amin(dim=1)
        hi = rotated.amax(dim=1)
        centre = (lo + hi) * 0.5
        extent = torch.clamp(hi - lo, min=EXTENT_FLOOR)
        normalised = (rotated - centre[:, None]) / extent[:, None] + 0.5
        # Explicit n_points: with no yaws, reshape(0, -1) would be ambiguous.
        density = query_density_grid(normalised.reshape(-1, 3), grid).reshape(n_yaws, points.shape[0])
        return density.sum(dim=1), hi - lo
