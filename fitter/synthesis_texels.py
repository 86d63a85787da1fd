"""Step (3) of the accelerated synthesis (:mod:`fitter.synthesis_accel`): every texel
matched against its own and its nearest completed representatives and filled from the
best, one chunk of texels at a time, in this process or as tasks on Dask
(:class:`fitter.engine.ChunkEngine`, ``fit -j N`` / ``--scheduler``).

On Dask a task carries the paths of the inputs' memory maps and of the saved
representatives (``synthesis_reps.npz``) and its own candidates, reads its rows, and
writes its chunk's outputs to a checkpoint in the work folder (``texels_A_B.npz``); this
process then copies the checkpoints into the output maps in texel order, so that the
saved state (chunks done) stays a prefix and an interrupted run resumes from the
finished checkpoints. Every chunk runs with single-threaded BLAS wherever it runs, so its
result does not depend on where (as the fit's chunks, :func:`fitter.pipeline._fit_chunk`).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from microfacet.files import write_npz_atomic
from microfacet.grid import NDFGrid
from microfacet.streaming import read_rows

from .synthesis_grow import SynthesisParams, blend, finish_texels, min_overlap_bins
from .synthesis_match import (ExampleSpectra, TargetSpectra, Turnable, correlations_paired,
                              integer_distances, refine_rotation, shape_features)

#: The outputs of a chunk, as :func:`fitter.synthesis_grow.finish_texels` writes them.
OUTPUTS = ("tables", "synthesized", "confidence", "complete")


class Representatives:
    """The completed representatives (tables, known bins, confidence) and what matching
    against them needs, computed once: shape features, spectra and turnable sets."""

    def __init__(self, tables, known, conf, reach):
        self.tables, self.known, self.conf = tables, known, conf
        self.g, self.c = shape_features(tables, known)
        self.spectra = ExampleSpectra(self.g[:, reach], known[:, reach])
        self.turn_g, self.turn_k, self.turn_t = Turnable(self.g), Turnable(known), Turnable(tables)


@lru_cache(maxsize=2)
def _saved_representatives(path: str, mtime: float, reach: bytes) -> Representatives:
    """A worker's representatives, read once per file (``mtime`` and ``reach`` key it)."""
    z = np.load(path)
    return Representatives(z["rep_tables"], z["rep_known"], z["rep_conf"],
                           np.frombuffer(reach, bool))


@dataclass(frozen=True)
class TexelChunk:
    """One chunk of step (3), everything a worker needs (so it pickles); ``tables``,
    ``observed`` and ``reps`` are arrays / a :class:`Representatives` in this process, or
    paths (``.npy`` maps, ``synthesis_reps.npz``) for a worker."""

    stage: str                      # "synthesis" (the engine's task names)
    texels: slice
    checkpoint: Path | None         # where a worker writes the chunk's outputs
    tables: object
    observed: object
    reps: object
    candidates: np.ndarray          # (b − a, n_candidates) representatives to search
    reach: np.ndarray               # (n_theta,) rings a rotation reaches
    params: SynthesisParams
    grid: NDFGrid


def fill_chunk(job: TexelChunk):
    """The chunk's outputs (:data:`OUTPUTS`, a dict) or, with a checkpoint, their file."""
    from threadpoolctl import threadpool_limits

    reps = job.reps
    if isinstance(reps, (str, Path)):
        reps = _saved_representatives(str(reps), Path(reps).stat().st_mtime, job.reach.tobytes())
    a, b = job.texels.start, job.texels.stop
    with threadpool_limits(limits=1):
        out = _fill(job.grid, job.params, job.reach, reps, read_rows(job.tables, a, b, np.float32, copy=True),
                    read_rows(job.observed, a, b, bool, copy=True), job.candidates)
    if job.checkpoint is None:
        return out
    return write_npz_atomic(job.checkpoint, **out)


def _fill(grid, params: SynthesisParams, reach, reps: Representatives, work, known, cand) -> dict:
    """Match texels (``work``, ``known``: their rows) against the candidate
    representatives ``cand`` by integer shifts, refine the best ``n_refine`` to sub-bin
    angles, blend them into the holes and finish the texels (fallback, confidence)."""
    n_phi, n = grid.n_phi, len(work)
    g, c = shape_features(work, known)
    ts = TargetSpectra(g[:, reach], known[:, reach])
    mo = min_overlap_bins(params, ts.count)
    rows = np.arange(n)
    n_cand = cand.shape[1]
    d_int, s_int = np.empty(cand.shape, np.float32), np.empty(cand.shape, np.int64)
    for j in range(n_cand):                  # integer-shift search against every candidate
        es = reps.spectra.take(cand[:, j])
        d = integer_distances(correlations_paired(ts, es, n_phi), mo[None], es.count[None], params.min_gain)
        s_int[:, j] = np.argmin(d, axis=0)
        d_int[:, j] = d[s_int[:, j], rows]
    keep = np.argsort(d_int, axis=1)[:, :min(params.n_refine, n_cand)]   # then the best only
    cand, s_int = np.take_along_axis(cand, keep, axis=1), np.take_along_axis(s_int, keep, axis=1)
    angle, dist, alpha = (np.empty(cand.shape, np.float32) for _ in range(3))
    for j in range(cand.shape[1]):
        angle[:, j], dist[:, j], alpha[:, j] = refine_rotation(
            g, known, reps.turn_g, reps.turn_k, s_int[:, j], mo, params.min_gain, params.substeps,
            rows=cand[:, j])
    holes = ~known & reach[None, :, None]
    vals, filled, fconf = blend(grid, reps.turn_t, reps.turn_k, cand, reps.conf[cand], angle, dist, alpha,
                                c, reps.c[cand], holes, params)
    work = np.where(filled, vals, work)
    known |= filled
    conf = np.ones(n)
    got = np.isfinite(fconf) & filled.reshape(n, -1).any(1)
    conf[got] = fconf[got]
    out = dict(tables=np.empty_like(work, np.float32), synthesized=np.zeros(work.shape, bool),
               confidence=np.zeros(n, np.float32), complete=np.zeros(n, bool))
    finish_texels(grid, 0, n, work, known, filled, conf, reach, params, *(out[k] for k in OUTPUTS))
    return out
