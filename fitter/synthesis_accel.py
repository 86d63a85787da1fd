"""The accelerated mode of example-based microfacet synthesis (docs/method.md §6): NDF
descriptors, their k-means clustering into representatives, and the matching of every
texel against the completed representatives, resumable from a work folder.

(1) Shape features subsampled to 32 values (4 θ bands × 8 φ sectors,
:func:`ndf_descriptors`) are clustered with MiniBatchKMeans into ~N/100 clusters
(:func:`default_clusters`, capped, so the cost stays linear in N); the member nearest
each centre stands for its cluster (:func:`cluster_representatives`). (2) The
representatives are completed among themselves by the brute-force rounds
(:func:`fitter.synthesis_grow.grow`). (3) Every texel is matched against its own
representative and its approximate nearest neighbours among the representatives
(scikit-learn NearestNeighbors / BallTree on the 32-value descriptors), now complete, and
filled from the best.

Resuming. With a work folder, the clustering and the completed representatives are
saved once (``synthesis_reps.npz``) and ``synthesis_state.json`` records the chunks of
step (3) already written; a rerun with the same input and parameters (the state's
fingerprint) goes on from there. The descriptors and the clustering are also used by
:mod:`fitter.dictionary`.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from microfacet.files import write_atomic, write_npz_atomic
from microfacet.grid import NDFGrid
from microfacet.streaming import read_rows, release

from .synthesis_grow import (SynthesisParams, blend, count_evaluations, finish_texels, grow,
                             min_overlap_bins)
from .synthesis_match import (ExampleSpectra, TargetSpectra, Turnable, correlations_paired,
                              integer_distances, refine_rotation, shape_features)


# -- descriptors and clusters -----------------------------------------------------------------
def chunk_ranges(n, size):
    """(a, b) ranges of ``size`` texels covering 0..n."""
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def band_sums(a, n: int, bands: int, axis: int):
    """Sums of ``a`` over ``bands`` equal runs of its ``n`` entries along ``axis``."""
    return np.add.reduceat(a, np.linspace(0, n, bands + 1).astype(int)[:-1], axis=axis)


def unit_descriptors(pooled) -> np.ndarray:
    """(T, ...) pooled values flattened per texel and scaled to unit L2 norm, float32."""
    pooled = pooled.reshape(len(pooled), -1)
    return (pooled / np.maximum(np.linalg.norm(pooled, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def ndf_descriptors(grid: NDFGrid, g, bands: int = 4, sectors: int = 8) -> np.ndarray:
    """NDF shape features subsampled to bands × sectors (= 32) block means, unit L2."""
    return unit_descriptors(band_sums(band_sums(g, grid.n_theta, bands, 1), grid.n_phi, sectors, 2))


def _descriptors_all(grid, tables, observed, params, progress):
    n = len(tables)
    desc = np.empty((n, 32), np.float32)
    for a, b in tqdm(chunk_ranges(n, params.chunk), desc="descriptors", disable=not progress,
                     leave=False):
        g, _ = shape_features(read_rows(tables, a, b, np.float32), read_rows(observed, a, b, bool))
        desc[a:b] = ndf_descriptors(grid, g)
    return desc


def default_clusters(n: int) -> int:
    """~1/100 as many centres as texels (the seed's figure), at least 16 and capped at
    1024: past that, more centres only repeat rotations and masks already represented,
    and the representatives' N² search would dominate."""
    return int(np.clip(round(n / 100), 16, 1024))


def cluster_representatives(desc, n_clusters, seed=0):
    """MiniBatchKMeans on the descriptors; returns labels (T,) and, per non-empty
    cluster, the index of the member nearest its centre (the representative) and the
    map cluster → representative slot."""
    from sklearn.cluster import MiniBatchKMeans

    n = len(desc)
    k = int(min(n_clusters, n))
    rng = np.random.default_rng(seed)
    sub = desc if n <= 50 * k else desc[np.sort(rng.choice(n, 50 * k, replace=False))]
    km = MiniBatchKMeans(n_clusters=k, random_state=seed, n_init=3,
                         batch_size=max(2048, 4 * k), max_iter=50).fit(sub)
    labels = np.empty(n, np.int64)
    best_d = np.full(k, np.inf)
    best_i = np.full(k, -1, np.int64)
    for a, b in chunk_ranges(n, 65536):
        lab = km.predict(desc[a:b])
        labels[a:b] = lab
        dist = np.linalg.norm(desc[a:b] - km.cluster_centers_[lab], axis=1)
        order = np.lexsort((dist, lab))
        first = np.r_[True, lab[order][1:] != lab[order][:-1]]
        cl, dd, ii = lab[order][first], dist[order][first], a + order[first]
        better = dd < best_d[cl]
        best_d[cl[better]], best_i[cl[better]] = dd[better], ii[better]
    used = np.flatnonzero(best_i >= 0)
    slot = np.full(k, -1, np.int64)
    slot[used] = np.arange(len(used))
    return labels, best_i[used], slot


# -- the work folder's state ---------------------------------------------------------------
def _state_fingerprint(tables, observed, params, n_clusters, seed):
    """What a resumed run must share with the interrupted one: sizes, parameters and a
    cheap checksum of 64 texels spread over the input."""
    probe = np.linspace(0, len(tables) - 1, min(64, len(tables))).astype(int)
    check = (float(np.sum(np.asarray(tables[probe], np.float64))),
             int(np.sum(np.asarray(observed[probe]))))
    return {"texels": int(len(tables)), "params": asdict(params), "checksum": list(check),
            "n_clusters": int(n_clusters), "seed": int(seed)}


def _save_state(path, state):
    write_atomic(path, lambda f: f.write(json.dumps(state).encode()))


# -- the accelerated search ---------------------------------------------------------------------
def accelerated(grid, tables, observed, reach, params: SynthesisParams, stats, n_clusters,
                seed, progress, workdir, out_tables, out_synth, out_conf, out_complete):
    """Steps (1)–(3) of the module docstring on ``tables``/``observed`` (T, nt, nφ), read
    ``params.chunk`` texels at a time; writes the ``out_*`` arrays (see
    :func:`fitter.synthesis_grow.finish_texels`) and adds to ``stats``. With ``workdir``
    the representatives and the finished chunks are kept there and a rerun resumes."""
    from sklearn.neighbors import NearestNeighbors

    n = len(tables)
    n_phi = grid.n_phi
    fp = _state_fingerprint(tables, observed, params, n_clusters, seed)
    release(tables)                            # the pages around the probed rows
    release(observed)
    state_path = Path(workdir) / "synthesis_state.json" if workdir is not None else None
    reps_path = Path(workdir) / "synthesis_reps.npz" if workdir is not None else None
    state = {}
    if state_path is not None and state_path.exists():
        state = json.loads(state_path.read_text())
        if state.get("fingerprint") != fp:
            state = {}

    # (1) + (2): cluster, then complete the representatives among themselves
    t = time.perf_counter()
    if state.get("reps_done") and reps_path.exists():
        z = np.load(reps_path)
        desc, rep_idx = z["desc"], z["rep_idx"]
        labels, slot = z["labels"], z["slot"]
        rep_tables, rep_known, rep_conf = z["rep_tables"], z["rep_known"], z["rep_conf"]
        stats.update(json.loads(str(z["stats"])))
    else:
        desc = _descriptors_all(grid, tables, observed, params, progress)
        labels, rep_idx, slot = cluster_representatives(desc, n_clusters, seed)
        stats["time_cluster_s"] = time.perf_counter() - t
        t = time.perf_counter()
        order = np.argsort(rep_idx)
        rep_tables = np.empty((len(rep_idx),) + grid.shape, np.float32)
        rep_known = np.empty((len(rep_idx),) + grid.shape, bool)
        rep_tables[order] = np.asarray(tables[rep_idx[order]], np.float32)
        rep_known[order] = np.asarray(observed[rep_idx[order]], bool)
        release(tables)                        # the pages around the rows just gathered
        release(observed)
        rep_conf = np.ones(len(rep_idx))
        grow(grid, rep_tables, rep_known, rep_conf, reach, params, stats, progress,
             desc="representatives")
        stats["time_representatives_s"] = time.perf_counter() - t
        if reps_path is not None:
            write_npz_atomic(reps_path, desc=desc, rep_idx=rep_idx, labels=labels, slot=slot,
                             rep_tables=rep_tables, rep_known=rep_known, rep_conf=rep_conf,
                             stats=json.dumps(stats))
            state = {"fingerprint": fp, "reps_done": True, "chunks_done": 0}
            _save_state(state_path, state)
    stats["clusters"] = int(len(rep_idx))
    rep_frac = (rep_known & reach[None, :, None]).reshape(len(rep_idx), -1).sum(1)
    stats["representatives_complete"] = float(np.mean(
        rep_frac >= (1.0 - params.complete_tolerance) * reach.sum() * n_phi))

    # (3): every texel against its representative and its nearest representatives
    t = time.perf_counter()
    rep_g, rep_c = shape_features(rep_tables, rep_known)
    rep_spec = ExampleSpectra(rep_g[:, reach], rep_known[:, reach])
    turn_g, turn_k, turn_t = Turnable(rep_g), Turnable(rep_known), Turnable(rep_tables)
    n_cand = int(min(params.n_candidates, len(rep_idx)))
    n_refine = int(min(params.n_refine, n_cand))
    nn = NearestNeighbors(n_neighbors=n_cand, algorithm="ball_tree").fit(desc[rep_idx])
    chunks = chunk_ranges(n, params.chunk)
    start = int(state.get("chunks_done", 0))
    for ci in tqdm(range(start, len(chunks)), desc="synthesis", disable=not progress,
                   initial=start, total=len(chunks)):
        a, b = chunks[ci]
        work = read_rows(tables, a, b, np.float32, copy=True)
        known = read_rows(observed, a, b, bool, copy=True)
        g, c = shape_features(work, known)
        ts = TargetSpectra(g[:, reach], known[:, reach])
        own = slot[labels[a:b]]
        cand = nn.kneighbors(desc[a:b], return_distance=False)
        has_own = (cand == own[:, None]).any(1)
        cand[~has_own, -1] = own[~has_own]
        mo = min_overlap_bins(params, ts.count)
        rows = np.arange(b - a)
        # integer-shift search against every candidate ...
        d_int = np.empty(cand.shape, np.float32)
        s_int = np.empty(cand.shape, np.int64)
        for j in range(n_cand):
            es = rep_spec.take(cand[:, j])
            st = correlations_paired(ts, es, n_phi)                  # 4 × (n_phi, P)
            d = integer_distances(st, mo[None], es.count[None], params.min_gain)
            s_int[:, j] = np.argmin(d, axis=0)
            d_int[:, j] = d[s_int[:, j], rows]
        # ... then the sub-bin refinement and the blend for the best n_refine only
        keep = np.argsort(d_int, axis=1)[:, :n_refine]
        cand = np.take_along_axis(cand, keep, axis=1)
        s_int = np.take_along_axis(s_int, keep, axis=1)
        angle = np.empty(cand.shape, np.float32)
        dist = np.empty(cand.shape, np.float32)
        alpha = np.empty(cand.shape, np.float32)
        for j in range(n_refine):
            angle[:, j], dist[:, j], alpha[:, j] = refine_rotation(
                g, known, turn_g, turn_k, s_int[:, j], mo, params.min_gain, params.substeps,
                rows=cand[:, j])
        count_evaluations(stats, (b - a) * n_cand, cand.size, n_phi, params.substeps)
        holes = ~known & reach[None, :, None]
        conf = np.ones(b - a)
        vals, filled, fconf = blend(grid, turn_t, turn_k, cand, rep_conf[cand],
                                    angle, dist, alpha, c, rep_c[cand], holes, params)
        work = np.where(filled, vals, work)
        known |= filled
        got = np.isfinite(fconf) & filled.reshape(b - a, -1).any(1)
        conf[got] = fconf[got]
        finish_texels(grid, a, b, work, known, filled, conf, reach, params, out_tables,
                      out_synth, out_conf, out_complete)
        if state_path is not None:
            for arr in (out_tables, out_synth, out_conf, out_complete):
                arr.flush()
            state["chunks_done"] = ci + 1
            _save_state(state_path, state)
        for arr in (out_tables, out_synth):
            release(arr[a:b])                  # written: out of the resident set
    stats["time_texels_s"] = time.perf_counter() - t
