"""Partial NDFs from a simulated single-view capture, for testing and benchmarking
synthesis (docs/method.md §4, §6) without running the rig.

The geometry is the fitter's reference capture (:func:`microfacet.reference.
test_manifest`, docs/method.md §4): a flat sample in z = 0 centred at the origin, a camera at
a fixed oblique position (45° from the normal, seen from −y), and point lights on a
planar grid 4 cm above the sample. Each texel sees the half
vectors h_q = normalize(i_q + o) as the gantry scans; the bins whose mirror light lies on
the scanned rectangle are the texel's observed mask. A partial
table is the true table on that mask, optionally with multiplicative noise and an
unknown per-texel scale (k_s F̂ is not known before synthesis, docs/method.md §5 step 6).

Everything is chunked over texels and writes into caller-provided (possibly
memory-mapped) float32 arrays, so the 800 × 800 benchmark input never exists twice.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from microfacet.capture import Manifest, Sample
from microfacet.grid import NDFGrid
from microfacet.material import Material
from microfacet.reference import test_manifest
from microfacet.streaming import release


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class ScanGeometry:
    """What the masks need from a capture manifest: the camera position and the
    rectangle of light positions the gantry scans (metres, world frame)."""

    camera: np.ndarray          # (3,)
    x_range: tuple              # light rectangle along x
    y_range: tuple              # and along y
    height: float               # light plane height above the sample

    @classmethod
    def from_manifest(cls, manifest: Manifest) -> "ScanGeometry":
        p = np.array([im.light_position for im in manifest.images], dtype=np.float64)
        return cls(np.asarray(manifest.camera.position, np.float64),
                   (p[:, 0].min(), p[:, 0].max()), (p[:, 1].min(), p[:, 1].max()),
                   float(np.median(p[:, 2])))


def default_manifest(texels=(32, 32), sample_size: float = 0.06) -> Manifest:
    """The fitter's reference geometry (:func:`microfacet.reference.test_manifest`) for a
    ``sample_size`` square sample: 45° camera from −y, lights 4 cm above."""
    return test_manifest(texels=tuple(texels), sample_size=(sample_size, sample_size),
                         lights=(4, 4))


def observed_masks(grid: NDFGrid, positions: np.ndarray, scan: ScanGeometry) -> np.ndarray:
    """Observed-bin masks (T, n_theta, n_phi) of texels at world ``positions`` (T, 3).

    The gantry sweeps the light over its rectangle, so a bin is observed when the light
    that mirrors the camera about its centre direction h, i = 2(o·h)h − o, meets the
    light plane inside the rectangle (the region that push-pull fills between the
    discrete samples, docs/method.md §5 step 4). The texel frame is the world frame
    (docs/method.md §1), so h needs no rotation.
    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    o = _unit(scan.camera[None, :] - positions)                             # (T, 3)
    h = grid.centre_directions.reshape(-1, 3)                               # (B, 3)
    oh = o @ h.T                                                            # (T, B)
    i = 2.0 * oh[..., None] * h[None, :, :] - o[:, None, :]                 # (T, B, 3)
    iz = i[..., 2]
    t = (scan.height - positions[:, None, 2]) / np.where(iz > 1e-6, iz, np.inf)
    px = positions[:, None, 0] + t * i[..., 0]
    py = positions[:, None, 1] + t * i[..., 1]
    mask = ((oh > 0) & (iz > 1e-6) & (px >= scan.x_range[0]) & (px <= scan.x_range[1])
            & (py >= scan.y_range[0]) & (py <= scan.y_range[1]))
    return mask.reshape(-1, *grid.shape)


@dataclass
class PartialCapture:
    """Partial tables with their masks and the ground truth they came from."""

    truth: np.ndarray       # (T, n_theta, n_phi) float32, in each texel's own scale
    tables: np.ndarray      # (T, n_theta, n_phi) float32, zero where unobserved
    observed: np.ndarray    # (T, n_theta, n_phi) bool
    scale: np.ndarray       # (T,) the unknown per-texel scale applied to the truth


def partial_capture(material: Material, manifest: Manifest | None = None, *,
                    noise: float = 0.0, scale_range=(1.0, 1.0), seed: int = 0,
                    out=None, chunk: int = 2048) -> PartialCapture:
    """Observe every texel of ``material`` with the geometry of ``manifest`` (default
    :func:`default_manifest`: a 6 cm sample with the material's texel grid).

    ``out`` may hold preallocated (e.g. np.memmap) arrays ``truth``, ``tables``,
    ``observed``; they are filled chunk by chunk (``truth`` None: not kept).
    """
    grid = material.grid
    h, w = material.height, material.width
    n = h * w
    manifest = default_manifest((w, h)) if manifest is None else manifest
    scan = ScanGeometry.from_manifest(manifest)
    pos = Sample(size=manifest.sample.size, texels=(w, h)).texel_positions().reshape(-1, 3)
    rng = np.random.default_rng(seed)
    scale = rng.uniform(*scale_range, size=n).astype(np.float32)
    if out is None:
        out = {"truth": np.empty((n, *grid.shape), np.float32),
               "tables": np.empty((n, *grid.shape), np.float32),
               "observed": np.empty((n, *grid.shape), bool)}
    rows_all, cols_all = np.divmod(np.arange(n), w)
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        truth = material.texel_ndfs(rows_all[a:b], cols_all[a:b]).astype(np.float32)
        truth *= scale[a:b, None, None]
        mask = observed_masks(grid, pos[a:b], scan)
        noisy = truth
        if noise > 0:
            noisy = truth * (1.0 + noise * rng.standard_normal(truth.shape)).astype(np.float32)
            np.maximum(noisy, 0.0, out=noisy)
        if out.get("truth") is not None:
            out["truth"][a:b] = truth
        out["tables"][a:b] = np.where(mask, noisy, 0.0)
        out["observed"][a:b] = mask
        for arr in out.values():               # memory maps: let the written pages go
            if arr is not None:
                release(arr[a:b])
    return PartialCapture(out["truth"], out["tables"], out["observed"], scale)


def relative_l2(estimate, truth, where) -> float:
    """‖estimate − truth‖ / ‖truth‖ over the bins ``where`` (all texels pooled)."""
    num = den = 0.0
    for a in range(0, len(truth), 8192):
        m = np.asarray(where[a:a + 8192])
        e = np.asarray(estimate[a:a + 8192], np.float64)
        t = np.asarray(truth[a:a + 8192], np.float64)
        num += float(np.sum(((e - t) ** 2)[m]))
        den += float(np.sum((t ** 2)[m]))
    return float(np.sqrt(num / den)) if den > 0 else 0.0
