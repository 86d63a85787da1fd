"""Point-light radiometry of the rig (docs/method.md §5, step 1), in the texel frame.

The sample is flat (n = +z), so the texel frame is the world frame and directions need
no rotation. For a texel at X, light q at P_q with radiant intensity L_q and the camera
at C:

    I_q(X) = f(X, i_q, o) · L_q · (n·i_q) / ||P_q − X||²            (forward)
    ρ_q(X) = I_q(X) · ||P_q − X||² / (L_q · (n·i_q))               (inverse, §5.1)

All functions broadcast: ``points`` (N, 3), lights (Q, 3) → arrays (Q, N, ...).
"""
from __future__ import annotations

import numpy as np


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def view_directions(camera_position, points) -> np.ndarray:
    """o: unit directions from the points towards the camera, (N, 3)."""
    return unit(np.asarray(camera_position)[None, :] - points)


def light_directions(light_positions, points) -> tuple[np.ndarray, np.ndarray]:
    """i_q and ||P_q − X||² for every light and point: (Q, N, 3), (Q, N)."""
    d = np.asarray(light_positions)[:, None, :] - points[None, :, :]
    dist2 = np.sum(d * d, axis=-1)
    return d / np.sqrt(dist2)[..., None], dist2


def irradiance_factor(wi, dist2) -> np.ndarray:
    """(n·i) / r² (clamped at the horizon): irradiance per unit radiant intensity."""
    return np.maximum(wi[..., 2], 0.0) / dist2


def radiance_from_brdf(f, intensity, wi, dist2) -> np.ndarray:
    """I_q = f · L_q · (n·i_q) / r²; ``f`` (Q, N, 3), ``intensity`` (Q, 3)."""
    return f * intensity[:, None, :] * irradiance_factor(wi, dist2)[..., None]


def brdf_from_radiance(radiance, intensity, wi, dist2) -> np.ndarray:
    """ρ_q = I_q · r² / (L_q (n·i_q)) (docs/method.md §5, step 1); NaN where the light is
    at or below the horizon."""
    e = irradiance_factor(wi, dist2)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = radiance / (intensity[:, None, :] * e[..., None])
    return np.where(e[..., None] > 0, rho, np.nan)
