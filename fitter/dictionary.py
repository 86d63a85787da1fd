"""The compact output of synthesis (docs/method.md §6): K canonical NDFs with a per-texel
index and rotation, in the material convention D_x(h) = D_index(R_z(−angle) h)
(microfacet.material), and its error against the completed tables.

    canonical, index, rotation = to_dictionary(grid, result.tables, n_atoms=8)
    err = dictionary_error(grid, result.tables, canonical, index, rotation)

Texels are clustered as in the accelerated synthesis (:mod:`fitter.synthesis_accel`),
but on rotation-invariant descriptors, and aligned to their cluster's reference by the
rotation search of :mod:`fitter.synthesis_match`.
"""
from __future__ import annotations

import numpy as np
import scipy.fft
from tqdm.auto import tqdm

from microfacet.grid import NDFGrid
from microfacet.streaming import read_rows

from .rotation_kernels import add_rows, rotate_rows
from .synthesis_accel import band_sums, chunk_ranges, cluster_representatives, unit_descriptors
from .synthesis_match import (ExampleSpectra, TargetSpectra, Turnable, correlations_paired,
                              integer_distances, refine_rotation, shape_features)


def _rotation_invariant_descriptors(grid, g, bands: int = 8, harmonics: int = 4):
    """|φ-spectrum| of the shape features, harmonics 0..3 pooled over 8 θ bands: 32 values
    that a rotation about n leaves unchanged (a cyclic shift only turns the phases)."""
    spec = np.abs(scipy.fft.rfft(g, axis=-1))[..., :harmonics]
    return unit_descriptors(band_sums(spec, grid.n_theta, bands, 1))


def to_dictionary(grid: NDFGrid, tables, *, n_atoms: int = 8, seed: int = 0,
                  chunk: int = 8192, progress: bool = False):
    """Compress completed tables into ``n_atoms`` canonical NDFs and a per-texel index and
    rotation, in the material convention: D_x ≈ NDFGrid.rotate(canonical[index[x]],
    rotation[x]) up to scale (canonical tables are normalised, docs/method.md §2; the
    scale is k_s's).

    Texels are clustered (MiniBatchKMeans) on rotation-invariant descriptors; each texel is
    aligned to its cluster's most central member by the same rotation search as synthesis
    (FFT over shifts + sub-bin refinement), and each canonical NDF is the mean of its
    members turned back by their angles.

    Parameters
    ----------
    grid : NDFGrid
        The tables' grid.
    tables : array_like, (T, n_theta, n_phi)
        Completed tables, each in its own scale (may be np.memmap).
    n_atoms : int
        Canonical NDFs K (at most T).
    seed : int
        Seed of the clustering.
    chunk : int
        Texels processed at a time.
    progress : bool
        Show a progress bar.

    Returns
    -------
    canonical : np.ndarray, (K, n_theta, n_phi) float32
    index : np.ndarray, (T,) int64
    rotation : np.ndarray, (T,) float32
        Radians in [0, 2π).
    """
    n = len(tables)
    full = np.ones((1,) + grid.shape, bool)
    desc = np.empty((n, 32), np.float32)
    for a, b in chunk_ranges(n, chunk):
        known = np.broadcast_to(full, (b - a,) + grid.shape)
        g, _ = shape_features(read_rows(tables, a, b, np.float32), known)
        desc[a:b] = _rotation_invariant_descriptors(grid, g)
    k = int(min(n_atoms, n))
    labels, ref_idx, slot = cluster_representatives(desc, k, seed) if k > 1 else (
        np.zeros(n, np.int64), np.array([0]), np.array([0]))
    index = slot[labels] if k > 1 else labels
    ref_tables = np.asarray(tables[np.sort(ref_idx)], np.float32)[np.argsort(np.argsort(ref_idx))]
    ref_known = np.broadcast_to(full, (len(ref_idx),) + grid.shape)
    ref_g, _ = shape_features(ref_tables, ref_known)
    ref_spec = ExampleSpectra(ref_g, ref_known)
    ref_turn_g, ref_turn_m = Turnable(ref_g), Turnable(ref_known)     # once, not per chunk
    canonical = np.zeros((len(ref_idx),) + grid.shape)
    counts = np.zeros(len(ref_idx))
    rotation = np.empty(n, np.float32)
    for a, b in tqdm(chunk_ranges(n, chunk), desc="dictionary", disable=not progress, leave=False):
        known = np.broadcast_to(full, (b - a,) + grid.shape)
        d = read_rows(tables, a, b, np.float32)
        g, _ = shape_features(d, known)
        ts = TargetSpectra(g, known)
        idx = index[a:b]
        st = correlations_paired(ts, ref_spec.take(idx), grid.n_phi)
        dist = integer_distances(st, 1.0, grid.size, 0)
        sh = np.argmin(dist, axis=0)
        angle, _, _ = refine_rotation(g, known, ref_turn_g, ref_turn_m, sh, 1.0, 0, rows=idx)
        rotation[a:b] = angle
        back = grid.normalise(rotate_rows(d, -angle))       # NDFGrid.rotate, compiled
        add_rows(canonical, idx, back)
        counts += np.bincount(idx, minlength=len(ref_idx))
    canonical = grid.normalise(canonical / np.maximum(counts, 1)[:, None, None])
    return canonical.astype(np.float32), index.astype(np.int64), rotation


def dictionary_error(grid: NDFGrid, tables, canonical, index, rotation, chunk: int = 8192):
    """Relative L2 error of the dictionary against the tables, each compared after
    normalisation (so up to scale), all texels pooled."""
    num = den = 0.0
    for a, b in chunk_ranges(len(tables), chunk):
        t = grid.normalise(read_rows(tables, a, b, np.float64))
        r = rotate_rows(canonical[index[a:b]], rotation[a:b])
        num += float(((r - t) ** 2).sum())
        den += float((t ** 2).sum())
    return float(np.sqrt(num / den))
