"""Image and NDF metrics of the round trip, on linear radiance.

- PSNR = 20 log10(peak / RMSE), peak = the maximum of the ground-truth image;
- relative RMSE = ‖test − ref‖₂ / ‖ref‖₂;
- SSIM (scikit-image) on the tone-mapped images (``tonemap``: scaled so the
  ground truth's 99th percentile is 1, clipped, gamma 2.2) as a perceptual metric;
- NDF statistics: the second moment (anisotropy direction and strength) and relative
  L2 errors of tables on chosen bins.
"""
from __future__ import annotations

import numpy as np

from microfacet.grid import NDFGrid


def _masked(ref, test, mask):
    ref, test = np.asarray(ref, np.float64), np.asarray(test, np.float64)
    if mask is None:
        return ref, test
    m = np.asarray(mask, bool)
    return ref[m], test[m]


def psnr(ref, test, peak: float | None = None, mask=None) -> float:
    """20 log10(peak / RMSE) in dB; peak defaults to max(ref). ∞ for identical images.
    With ``mask`` (H, W), only those pixels count."""
    ref, test = _masked(ref, test, mask)
    peak = float(np.max(ref)) if peak is None else float(peak)
    mse = float(np.mean((test - ref) ** 2))
    if mse == 0.0:
        return float("inf")
    return 10.0 * np.log10(peak * peak / mse) if peak > 0 else float("-inf")


def relative_rmse(ref, test, mask=None) -> float:
    ref, test = _masked(ref, test, mask)
    den = np.sqrt(np.sum(ref * ref))
    return float(np.sqrt(np.sum((test - ref) ** 2)) / den) if den > 0 else float("inf")


def tonemap(img, scale: float) -> np.ndarray:
    """Display transform shared by all images of one comparison: x·scale, clip, gamma 2.2."""
    return np.clip(np.asarray(img) * scale, 0.0, 1.0) ** (1.0 / 2.2)


def display_scale(ref) -> float:
    """1 / (99th percentile of the ground truth), so highlights are not all clipped."""
    p = float(np.percentile(np.asarray(ref), 99.0))
    return 1.0 / p if p > 0 else 1.0


def ssim(ref, test, scale: float | None = None, mask=None) -> float | None:
    """SSIM of the tone-mapped images (scikit-image), averaged over ``mask`` if given;
    None when the image is too small (< 7 px)."""
    from skimage.metrics import structural_similarity

    ref, test = np.asarray(ref), np.asarray(test)
    if min(ref.shape[:2]) < 7:
        return None
    s = display_scale(ref if mask is None else ref[np.asarray(mask, bool)]) if scale is None else scale
    _, smap = structural_similarity(tonemap(ref, s), tonemap(test, s), channel_axis=-1,
                                    data_range=1.0, full=True)
    smap = smap.mean(-1)
    return float(smap.mean() if mask is None else smap[np.asarray(mask, bool)].mean())


def image_metrics(ref, test, mask=None) -> dict:
    """PSNR, relative RMSE and SSIM of ``test`` against ``ref`` (on ``mask`` if given)."""
    return {"psnr": psnr(ref, test, mask=mask), "rel_rmse": relative_rmse(ref, test, mask),
            "ssim": ssim(ref, test, mask=mask)}


def stack_metrics(refs, tests) -> dict:
    """Per-image metrics of a stack (K, H, W, 3), averaged (PSNR averaged in dB), plus
    the pooled PSNR over the whole stack (peak = its maximum)."""
    per = [image_metrics(r, t) for r, t in zip(refs, tests)]
    ss = [p["ssim"] for p in per if p["ssim"] is not None]
    finite = [p["psnr"] for p in per if np.isfinite(p["psnr"])]
    return {"psnr": float(np.mean(finite)) if finite else float("inf"),
            "psnr_min": float(np.min(finite)) if finite else float("inf"),
            "psnr_pooled": psnr(refs, tests),
            "rel_rmse": relative_rmse(refs, tests),
            "ssim": float(np.mean(ss)) if ss else None,
            "images": len(per)}


# -- NDF analysis ------------------------------------------------------------------------------
def ndf_second_moment(grid: NDFGrid, tables) -> np.ndarray:
    """M = ∫ D(h) (h_x, h_y)ᵀ(h_x, h_y) cos θ_h dω per table (..., 2, 2) (bin quadrature)."""
    tables = np.asarray(tables, np.float64)
    h = grid.centre_directions
    w = grid.solid_angles * h[..., 2]
    hx, hy = h[..., 0], h[..., 1]
    wd = tables * w
    mxx = np.sum(wd * hx * hx, axis=(-2, -1))
    myy = np.sum(wd * hy * hy, axis=(-2, -1))
    mxy = np.sum(wd * hx * hy, axis=(-2, -1))
    return np.stack([np.stack([mxx, mxy], -1), np.stack([mxy, myy], -1)], -2)


def anisotropy(grid: NDFGrid, tables) -> tuple[np.ndarray, np.ndarray]:
    """Direction (radians in [0, π), the axis along which the NDF is widest) and strength
    1 − λ_min/λ_max ∈ [0, 1] of each table's slope spread."""
    m = ndf_second_moment(grid, tables)
    mxx, myy, mxy = m[..., 0, 0], m[..., 1, 1], m[..., 0, 1]
    angle = np.mod(0.5 * np.arctan2(2.0 * mxy, mxx - myy), np.pi)
    tr, det = mxx + myy, mxx * myy - mxy * mxy
    disc = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    lmax, lmin = 0.5 * tr + disc, 0.5 * tr - disc
    return angle, np.where(lmax > 0, 1.0 - lmin / np.maximum(lmax, 1e-300), 0.0)


def material_anisotropy(material) -> tuple[np.ndarray, np.ndarray]:
    """Per-texel anisotropy direction and strength (H, W) of a material's NDFs."""
    angle, strength = anisotropy(material.grid, material.ndf)
    rot = material.rotation
    return np.mod(angle[material.ndf_index] + rot, np.pi), strength[material.ndf_index]


def ndf_relative_l2(grid: NDFGrid, est, ref, mask=None) -> np.ndarray:
    """‖est − ref‖ / ‖ref‖ per table, weighted by the bins' projected solid angle, over
    ``mask`` (the bins compared) or all bins."""
    w = grid.solid_angles * np.cos(grid.theta_centres)[:, None]
    m = np.ones(np.shape(ref), bool) if mask is None else np.asarray(mask, bool)
    num = np.sum(w * m * (np.asarray(est) - ref) ** 2, axis=(-2, -1))
    den = np.sum(w * m * np.asarray(ref) ** 2, axis=(-2, -1))
    return np.sqrt(num / np.maximum(den, 1e-300))


