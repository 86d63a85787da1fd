"""Example-based microfacet synthesis (docs/method.md §6; Wang et al. 2008): complete every
texel's partial NDF from rotated partial NDFs of other texels. This module is the entry
point, :func:`synthesize`; the pieces live in

- :mod:`fitter.synthesis_match`: the distance between partial NDFs over every rotation;
- :mod:`fitter.synthesis_grow`: the tuning, the blend of matches, the growth rounds and
  the confidence;
- :mod:`fitter.synthesis_accel`: the accelerated mode (descriptors, clustering,
  representatives, resumable work-folder state);
- :mod:`fitter.synthesis_texels`: its per-texel stage, chunk by chunk, here or on Dask;
- :mod:`fitter.fallback`: the rings synthesis reaches and the fill of the others;
- :mod:`fitter.dictionary`: the compact output (K canonical NDFs, per-texel index and
  rotation).

    result = synthesize(grid, tables, observed)            # accelerated (default)
    result = synthesize(grid, tables, observed, method="brute")   # the reference
    canonical, index, rotation = fitter.dictionary.to_dictionary(grid, result.tables)

Matching: the distance between a target x and an example y turned by r is the relative
residual of the best scaled fit of their shape features on the overlap of their known
masks (so the unknown per-texel scale drops out), at least ``min_overlap`` bins; one FFT
along φ gives every cyclic shift at once and a closed-form sub-bin search refines the
angle to 1/12 of a bin (1152 angles). Each incomplete texel fills its holes from its best
matches; filled bins become known and serve as examples in the next round. Rings of the
hemisphere that no rotation reaches are left to :func:`fitter.fallback.fallback_fill`.

Modes. ``brute``: every incomplete texel against every texel, each round
(N² pairs × n_φ shifts). ``accelerated``: the texels are clustered, the clusters'
representatives are completed among themselves by the brute-force rounds, and every
texel is then matched against its nearest representatives only. Both modes count their
NDF-to-NDF distance evaluations (one per (target, example) pair, covering every
rotation) and the rotations evaluated.

Memory. Inputs may be np.memmap (T × 3072 float32 = 7.9 GB at 800²): they are read in
chunks of ``chunk`` texels, never copied whole; with ``workdir`` the outputs are .npy
memory maps there and the run resumes from the last finished chunk. Each chunk's pages of
the maps, read or written, leave the resident set once it is done
(:mod:`microfacet.streaming`), so the peak memory does not grow with the maps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microfacet.files import new_memmap
from microfacet.grid import NDFGrid

from .fallback import reachable_rings
from .synthesis_accel import accelerated, default_clusters
from .synthesis_grow import SynthesisParams, finish_texels, grow

#: Largest input the brute-force reference accepts (its cost is N² per round).
BRUTE_LIMIT = 20000


@dataclass
class SynthesisResult:
    """Output of :func:`synthesize`; arrays are (T, n_theta, n_phi) / (T,)."""

    tables: np.ndarray          # completed tables, each in its input's scale
    synthesized: np.ndarray     # bool: bin filled by synthesis
    confidence: np.ndarray      # [0, 1]
    complete: np.ndarray        # bool: every reachable bin is observed or synthesised
    stats: dict = field(default_factory=dict)


def _outputs(workdir, n, grid):
    """The result's arrays: in memory, or .npy memory maps in ``workdir`` (reopened when a
    previous run left them there with the right shape, so that it can resume)."""
    shape = (n, grid.n_theta, grid.n_phi)
    if workdir is None:
        return (np.empty(shape, np.float32), np.zeros(shape, bool), np.zeros(n, np.float32),
                np.zeros(n, bool))
    w = Path(workdir)
    mode = "r+" if (w / "tables.npy").exists() else "w+"

    def mm(name, dtype, shp):
        p = w / f"{name}.npy"
        if mode == "r+":
            a = np.load(p, mmap_mode="r+")
            if a.shape == shp:
                return a
        return new_memmap(p, dtype, shp)
    return (mm("tables", np.float32, shape), mm("synthesized", bool, shape),
            mm("confidence", np.float32, (n,)), mm("complete", bool, (n,)))


def synthesize(grid: NDFGrid, tables, observed, *, method: str = "accelerated",
               min_overlap: float = 0.3, n_clusters: int | None = None,
               progress: bool = True, seed: int = 0, workdir=None, engine=None,
               **tuning) -> SynthesisResult:
    """Complete partial NDFs by example-based microfacet synthesis (docs/method.md §6).

    Parameters
    ----------
    grid : NDFGrid
        The tables' grid.
    tables : array_like, (T, n_theta, n_phi)
        Partial NDFs, each in its own unknown scale, meaningful where ``observed``; may
        be np.memmap (read ``chunk`` texels at a time).
    observed : array_like of bool, (T, n_theta, n_phi)
        The bins each texel observed.
    method : {"accelerated", "brute"}
        Clustering + approximate nearest neighbours, or every texel against every texel
        (the reference, for at most :data:`BRUTE_LIMIT` texels).
    min_overlap : float
        Least overlap of two masks: a fraction of the target's known bins (< 1) or a bin
        count (≥ 1).
    n_clusters : int, optional
        k-means centres of the accelerated mode (default :func:`default_clusters`).
    progress : bool
        Show progress bars.
    seed : int
        Seed of the clustering.
    workdir : path, optional
        Keep the outputs there as .npy memory maps, with the state that lets an
        interrupted run resume.
    engine : fitter.engine.ChunkEngine, optional
        Where the accelerated mode's per-texel chunks run: with one that uses Dask, a
        ``workdir`` and memory-mapped inputs, on its workers
        (:mod:`fitter.synthesis_texels`); else here. The result does not depend on it.
    **tuning
        Further :class:`SynthesisParams` fields.

    Returns
    -------
    SynthesisResult
        Completed tables in each texel's input scale (unreachable rings filled by
        :func:`fitter.fallback.fallback_fill`), the synthesised bins, the per-texel
        confidence and completeness, and ``stats`` (distance and rotation counts, rounds,
        times).

    Raises
    ------
    ValueError
        For an unknown ``method``, mismatched shapes, or too many texels for "brute".
    """
    if method not in ("accelerated", "brute"):
        raise ValueError(f"unknown synthesis method {method!r} (accelerated or brute)")
    shape = (grid.n_theta, grid.n_phi)
    if tuple(tables.shape[-2:]) != shape or tuple(observed.shape) != tuple(tables.shape):
        raise ValueError(f"tables {tables.shape} and observed {observed.shape} must both be "
                         f"(T, {grid.n_theta}, {grid.n_phi})")
    params = SynthesisParams(min_overlap=min_overlap, **tuning)
    n = len(tables)
    t0 = time.perf_counter()
    stats = {"method": method, "texels": n, "distance_evaluations": 0,
             "rotations_evaluated": 0, "angles_resolved": grid.n_phi * params.substeps,
             "rounds": 0}
    reach = reachable_rings(observed)
    stats["reachable_rings"] = int(reach.sum())
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
    out_tables, out_synth, out_conf, out_complete = _outputs(workdir, n, grid)

    if method == "brute":
        if n > BRUTE_LIMIT:
            raise ValueError(f"brute-force synthesis is the reference for small inputs "
                             f"(≤ {BRUTE_LIMIT} texels); got {n}: use method='accelerated'")
        work = np.array(tables, dtype=np.float32)
        known = np.array(observed, dtype=bool)
        conf = np.ones(n)
        synth = grow(grid, work, known, conf, reach, params, stats, progress)
        finish_texels(grid, 0, n, work, known, synth, conf, reach, params, out_tables,
                      out_synth, out_conf, out_complete)
        stats["time_total_s"] = time.perf_counter() - t0
    else:
        n_clusters = default_clusters(n) if n_clusters is None else int(n_clusters)
        accelerated(grid, tables, observed, reach, params, stats, n_clusters, seed,
                    progress, workdir, out_tables, out_synth, out_conf, out_complete, engine)
        stats["time_total_s"] = time.perf_counter() - t0
    stats["complete_fraction"] = float(np.mean(out_complete))
    stats["confidence_mean"] = float(np.mean(out_conf))
    return SynthesisResult(out_tables, out_synth, out_conf, out_complete, stats)
