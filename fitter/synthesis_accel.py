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

from .synthesis_grow import SynthesisParams, count_evaluations, grow
from .synthesis_match import shape_features
from .synthesis_texels import OUTPUTS, Representatives, TexelChunk, fill_chunk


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
def _texel_chunk(grid, params, reach, tables, observed, reps, nn, desc, own, a, b, folder):
    """Step (3)'s job for texels a:b: their candidates (the nearest representatives, with
    their own cluster's in the last place if it is not among them), and its checkpoint in
    ``folder`` (None: the job returns its outputs)."""
    cand = nn.kneighbors(desc[a:b], return_distance=False)
    has_own = (cand == own[:, None]).any(1)
    cand[~has_own, -1] = own[~has_own]
    checkpoint = None if folder is None else folder / f"texels_{a:09d}_{b:09d}.npz"
    return TexelChunk("synthesis", slice(a, b), checkpoint, tables, observed, reps, cand, reach, params, grid)


def accelerated(grid, tables, observed, reach, params: SynthesisParams, stats, n_clusters,
                seed, progress, workdir, out_tables, out_synth, out_conf, out_complete, engine=None):
    """Steps (1)–(3) of the module docstring on ``tables``/``observed`` (T, nt, nφ), read
    ``params.chunk`` texels at a time; writes the ``out_*`` arrays (see
    :func:`fitter.synthesis_grow.finish_texels`) and adds to ``stats``. With ``workdir``
    the representatives and the finished chunks are kept there and a rerun resumes. With
    an ``engine`` that uses Dask, memory-mapped inputs and a ``workdir``, step (3)'s chunks
    are its tasks (:mod:`fitter.synthesis_texels`)."""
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
        if workdir is not None:                # chunk checkpoints of other representatives
            for stale in Path(workdir).glob("texels_*.npz"):
                stale.unlink()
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
    reps = Representatives(rep_tables, rep_known, rep_conf, reach)
    n_cand = int(min(params.n_candidates, len(rep_idx)))
    nn = NearestNeighbors(n_neighbors=n_cand, algorithm="ball_tree").fit(desc[rep_idx])
    chunks = chunk_ranges(n, params.chunk)
    start = int(state.get("chunks_done", 0))
    on_dask = engine is not None and reps_path is not None and engine.uses_dask(len(chunks) - start) \
        and all(isinstance(x, np.memmap) for x in (tables, observed))
    if on_dask:                                # a worker reads files and writes a checkpoint
        for x in (tables, observed):
            x.flush()
        sources, folder = (Path(tables.filename), Path(observed.filename), reps_path), Path(workdir).absolute()
    else:
        sources, folder = (tables, observed, reps), None
    jobs = [_texel_chunk(grid, params, reach, *sources, nn, desc, slot[labels[a:b]], a, b, folder)
            for a, b in chunks[start:]]
    if on_dask:
        with tqdm(total=len(chunks), initial=start, desc="synthesis (texels)", disable=not progress) as bar:
            engine.run([j for j in jobs if not j.checkpoint.is_file()], bar, "fitter.synthesis_texels:fill_chunk")
    for ci, job in enumerate(tqdm(jobs, desc="synthesis", disable=not progress or on_dask), start):
        a, b = job.texels.start, job.texels.stop
        if on_dask:
            with np.load(job.checkpoint) as z:
                out = {k: z[k] for k in OUTPUTS}
        else:
            out = fill_chunk(job)
        count_evaluations(stats, (b - a) * n_cand, job.candidates.shape[0] * min(params.n_refine, n_cand),
                          grid.n_phi, params.substeps)
        for arr, k in zip((out_tables, out_synth, out_conf, out_complete), OUTPUTS):
            arr[a:b] = out[k]
        if state_path is not None:
            for arr in (out_tables, out_synth, out_conf, out_complete):
                arr.flush()
            state["chunks_done"] = ci + 1
            _save_state(state_path, state)
        if on_dask:
            job.checkpoint.unlink(missing_ok=True)
        for arr in (out_tables, out_synth):
            release(arr[a:b])                  # written: out of the resident set
    stats["time_texels_s"] = time.perf_counter() - t
