"""Example-based microfacet synthesis (docs/method.md §6; Wang et al. 2008): complete every
texel's partial NDF from rotated partial NDFs of other texels.

    result = synthesize(grid, tables, observed)            # accelerated (default)
    result = synthesize(grid, tables, observed, method="brute")   # the reference
    canonical, index, rotation = to_dictionary(grid, result.tables)

Matching (see :mod:`fitter.synthesis_match`): the distance between a target x and an
example y turned by r is the relative residual of the best scaled fit of their shape
features on the overlap of their known masks (so the unknown per-texel scale drops
out), at least ``min_overlap`` bins; one FFT along φ gives every cyclic shift at once
and a closed-form sub-bin search refines the angle to 1/12 of a bin (1152 angles).

Completion (``_grow``): each incomplete texel takes its ``n_matches`` best (example,
angle) pairs that bring bins it does not know yet, with distance ≤ ``max_distance``,
and fills its holes with their weighted blend, each example rescaled by the fitted
factor and turned with NDFGrid.rotate (the material convention D_x(h) =
D_y(R_z(−angle) h)). Filled bins become known, so completed texels are better examples
in the next round; rounds repeat until every texel is complete or nothing improves.
A ring of the hemisphere that no texel observed cannot be reached by any rotation about
n (rotation keeps θ_h); such rings are left to :func:`fallback_fill` and do not count
against completeness.

Modes. ``brute``: every incomplete texel against every texel, each round
(N² pairs × n_φ shifts). ``accelerated``: (1) shape features subsampled to 32 values
(4 θ bands × 8 φ sectors) are clustered with MiniBatchKMeans into ~N/100 clusters
(capped, so the cost stays linear in N); the member nearest each centre stands for its
cluster; (2) the representatives are completed among themselves by the brute-force
rounds; (3) every texel is matched against its own representative and its approximate
nearest neighbours among the representatives (scikit-learn NearestNeighbors / BallTree
on the 32-value descriptors), now complete, and filled from the best. Both modes count
their NDF-to-NDF distance evaluations (one per (target, example) pair, covering every
rotation) and the rotations evaluated.

Confidence. A fill's confidence is exp(−d/``confidence_scale``) times that of the
example it came from (errors propagate through the growth); a texel's confidence is the
lowest over its fills times the share of its unobserved (reachable) bins that synthesis
filled. A texel
whose NDF has no good example elsewhere gets no fill (d > max_distance), stays
incomplete and is reported with low confidence rather than silently filled.

Memory. Inputs may be np.memmap (T × 3072 float32 = 7.9 GB at 800²): they are read in
chunks of ``chunk`` texels, never copied whole; with ``workdir`` the outputs are .npy
memory maps there and the run resumes from the last finished chunk.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import scipy.fft
from tqdm.auto import tqdm

from microfacet.files import write_atomic, write_npz_atomic
from microfacet.grid import NDFGrid

from .synthesis_match import (FEATURE_POWER, SUBSTEPS, ExampleSpectra, TargetSpectra,
                              correlations_all, correlations_paired, integer_distances,
                              Turnable, refine_rotation, rotate_masks, rotate_tables,
                              shape_features)

#: Largest input the brute-force reference accepts (its cost is N² per round).
BRUTE_LIMIT = 20000


@dataclass
class SynthesisParams:
    """Tuning of the search; the defaults are those the tests and benchmark use."""

    min_overlap: float = 0.3        # < 1: fraction of the target's known bins; ≥ 1: bins
    min_gain: int = 1               # an example must bring at least this many new bins
    max_distance: float = 0.02      # matches worse than this are not used
    confidence_scale: float = 0.01  # confidence of a match: exp(−d / confidence_scale)
    n_matches: int = 4              # matches blended per texel and round
    n_candidates: int = 4           # representatives searched per texel (accelerated)
    n_refine: int = 2               # of which the best are refined and blended
    substeps: int = SUBSTEPS        # sub-bin rotation steps
    max_rounds: int = 30
    min_progress: float = 0.1       # stop growing when a round fills less of the holes
    complete_tolerance: float = 0.02  # complete: at most this fraction of reachable bins unknown
    chunk: int = 2048               # texels per chunk in the per-texel passes


@dataclass
class SynthesisResult:
    """Output of :func:`synthesize`; arrays are (T, n_theta, n_phi) / (T,)."""

    tables: np.ndarray          # completed tables, each in its input's scale
    synthesized: np.ndarray     # bool: bin filled by synthesis
    confidence: np.ndarray      # [0, 1]
    complete: np.ndarray        # bool: every reachable bin is observed or synthesised
    stats: dict = field(default_factory=dict)


# -- the fallback --------------------------------------------------------------------------
def fallback_fill(grid: NDFGrid, tables, observed, *, out=None, chunk: int = 8192):
    """The unsynthesised completion of what synthesis cannot reach. Within each ring, every bin not in ``observed``
    is interpolated linearly in φ (periodically) between the nearest observed bins on
    either side. A ring with no observed bin is filled azimuth by azimuth from the rings
    that have one: linearly in θ between the nearest below and above; beyond the last
    one (towards the horizon, where no view reaches) as an exponential tail in θ through
    the last two, never rising; before the first one (at the pole) as a copy of it. A
    texel with no observed bin is left at 0. Observed bins are kept.

    ``tables`` (T, n_theta, n_phi), ``observed`` bool of the same shape; returns float32
    tables (written into ``out`` if given), processed ``chunk`` texels at a time.
    """
    n = len(tables)
    nt, nphi = grid.n_theta, grid.n_phi
    if out is None:
        out = np.empty((n, nt, nphi), np.float32)
    j2 = np.arange(2 * nphi)
    for a in range(0, n, chunk):
        d = np.asarray(tables[a:a + chunk], dtype=np.float32)
        m = np.asarray(observed[a:a + chunk], dtype=bool)
        # nearest observed bin before and after each bin, periodic in φ (doubled axis)
        m2 = np.concatenate([m, m], axis=2)
        prev = np.maximum.accumulate(np.where(m2, j2, -1), axis=2)[..., nphi:]
        nxt = np.minimum.accumulate(np.where(m2, j2, 4 * nphi)[..., ::-1], axis=2)[..., ::-1][..., :nphi]
        has = m.any(2)
        prev = np.where(has[..., None], prev, nphi)              # unused where ring empty
        nxt = np.where(has[..., None], nxt, nphi)
        j = np.arange(nphi, 2 * nphi)
        span = np.maximum(nxt + nphi - prev, 1)                  # nxt indexes the first copy
        t = ((j - prev) / span).astype(np.float32)
        vp = np.take_along_axis(d, prev % nphi, axis=2)
        vn = np.take_along_axis(d, nxt % nphi, axis=2)
        along = (1.0 - t) * vp + t * vn
        along = np.where(has[..., None], along, 0.0)
        filled = np.where(has[..., None], along, _continue_rings(grid, along, has))
        out[a:a + chunk] = np.where(m, d, filled)
    return out


def _continue_rings(grid, along, has):
    """Values (T, nt, nφ) for the rings without observation (``has`` (T, nt) false), from
    the φ-interpolated rings ``along`` (see :func:`fallback_fill`)."""
    nt = grid.n_theta
    rings = np.arange(nt)
    theta = grid.theta_centres
    below = np.maximum.accumulate(np.where(has, rings, -1), axis=1)
    above = np.minimum.accumulate(np.where(has, rings, nt)[:, ::-1], axis=1)[:, ::-1]
    # the observed ring before the one below: below[below − 1]
    below2 = np.take_along_axis(np.concatenate([np.full((len(has), 1), -1), below], 1),
                                np.maximum(below, 0), axis=1)
    below2 = np.where(below > 0, below2, -1)
    bi, ai, b2 = (np.clip(x, 0, nt - 1) for x in (below, above, below2))
    vb = np.take_along_axis(along, bi[..., None], axis=1)
    va = np.take_along_axis(along, ai[..., None], axis=1)
    v2 = np.take_along_axis(along, b2[..., None], axis=1)
    tb, ta, t2 = theta[bi][..., None], theta[ai][..., None], theta[b2][..., None]
    tr = theta[None, :, None]
    between = vb + (va - vb) * ((tr - tb) / np.maximum(ta - tb, 1e-12))
    # one decay rate per ring pair (azimuthal means): per-azimuth ratios are noisy at the
    # rim, where the last rings are themselves partly interpolated
    mb, m2 = vb.mean(-1, keepdims=True), v2.mean(-1, keepdims=True)
    ratio = np.clip(mb / np.where(m2 > 0, m2, np.inf), 0.0, 1.0)
    tail = np.where((below2 >= 0)[..., None],
                    vb * np.power(ratio, (tr - tb) / np.maximum(tb - t2, 1e-12)), vb)
    inside = ((below >= 0) & (above < nt))[..., None]
    beyond = ((below >= 0) & (above >= nt))[..., None]
    return np.where(inside, between, np.where(beyond, tail, va)).astype(np.float32)


def reachable_rings(observed, min_fraction: float = 0.5, chunk: int = 65536) -> np.ndarray:
    """Rings (n_theta,) that synthesis works on: those where the texels together observed
    at least ``min_fraction`` of the azimuths. Rotation about n keeps θ_h, so a ring that
    nobody observed cannot be filled by any example, and a rim ring seen over a narrow
    arc only is mostly out of reach too; both are left to :func:`fallback_fill`'s tail."""
    union = None
    for a in range(0, len(observed), chunk):
        u = np.asarray(observed[a:a + chunk]).any(axis=0)
        union = u if union is None else union | u
    return union.mean(axis=1) >= min_fraction


# -- blending the matches -----------------------------------------------------------------
def _blend(grid, ex_tables: Turnable, ex_known: Turnable, ex_rows, ex_conf, angle, dist,
           alpha, c_target, c_example, holes, params: SynthesisParams):
    """Fill ``holes`` (A, nt, nφ) of A targets from k matches each ((A, k) arrays; the
    examples are rows ``ex_rows`` of the sets ``ex_tables``/``ex_known``). Returns values
    (A, nt, nφ) float32, the filled mask and the fill confidence (A,) (NaN where no match
    was accepted)."""
    a, k = angle.shape
    shp = (a, k, grid.n_theta, grid.n_phi)
    accepted = np.isfinite(dist) & (dist <= params.max_distance)
    dmin = np.min(np.where(accepted, dist, np.inf), axis=1, keepdims=True)
    w = np.where(accepted, np.exp(-(dist - np.where(np.isfinite(dmin), dmin, 0.0))
                                  / (np.where(np.isfinite(dmin), dmin, 0.0) + 1e-4)), 0.0)
    rot = rotate_tables(ex_tables, angle.ravel(), ex_rows.ravel()).reshape(shp)
    rot_known = rotate_masks(ex_known, angle.ravel(), ex_rows.ravel()).reshape(shp)
    # the fitted feature scale a of g = (D/c)^p turns into D_x ≈ a^(1/p) (c_x/c_y) D_y
    scale = np.power(np.maximum(alpha, 0.0), 1.0 / FEATURE_POWER) * c_target[:, None] / c_example
    wv = (w[:, :, None, None] * (rot_known & holes[:, None])).astype(np.float32)
    den = wv.sum(1)
    num = (wv * scale[:, :, None, None].astype(np.float32) * rot).sum(1)
    filled = den > 0
    values = np.where(filled, num / np.where(filled, den, 1.0), 0.0).astype(np.float32)
    wsum = w.sum(1)
    match_conf = np.exp(-np.where(accepted, dist, 0.0) / params.confidence_scale) * ex_conf
    fill_conf = np.where(wsum > 0, (w * match_conf).sum(1) / np.where(wsum > 0, wsum, 1.0), np.nan)
    return values, filled, fill_conf


def _min_overlap(params, count):
    mo = params.min_overlap
    return np.maximum(mo * count, 8.0) if mo < 1 else np.full(count.shape, float(mo))


def _count(stats, pairs, refined, n_phi, substeps):
    stats["distance_evaluations"] += int(pairs)
    stats["rotations_evaluated"] += int(pairs) * n_phi + int(refined) * 2 * substeps


# -- growing: every incomplete texel against every texel, round after round ----------------
def _grow(grid: NDFGrid, tables, known, conf, reach, params: SynthesisParams, stats,
          progress=False, desc="synthesis rounds"):
    """Complete the (small, in-memory) set ``tables`` (n, nt, nφ) float32 with masks
    ``known`` in place (docs/method.md §6); returns the synthesised mask. ``conf`` (n,) is
    lowered in place to the confidence of the fills each texel received."""
    n = len(tables)
    n_phi = grid.n_phi
    synthesized = np.zeros_like(known)
    k = max(1, min(params.n_matches, n - 1))
    bar = tqdm(total=None, desc=desc, disable=not progress, leave=False)
    for _ in range(params.max_rounds):
        holes = ~known & reach[None, :, None]
        targets = np.flatnonzero(holes.reshape(n, -1).any(1))
        if len(targets) == 0 or n < 2:
            break
        g, c = shape_features(tables, known)
        # rings nobody observed hold nothing to correlate
        ex = ExampleSpectra(g[:, reach], known[:, reach])
        turn_g, turn_k, turn_t = Turnable(g), Turnable(known), Turnable(tables)
        new_tables, new_known, new_conf = tables.copy(), known.copy(), conf.copy()
        step = max(1, min(256, 2 ** 23 // (n * n_phi)))
        n_filled = 0
        for a in range(0, len(targets), step):
            tg = targets[a:a + step]
            rows = np.arange(len(tg))
            ts = TargetSpectra(g[tg][:, reach], known[tg][:, reach])
            st = correlations_all(ts, ex, n_phi)                     # 4 × (n_phi, A, n)
            mo = _min_overlap(params, ts.count)[None, :, None]
            d = integer_distances(st, mo, ex.count[None, None, :], params.min_gain)
            d[:, rows, tg] = np.inf                                  # not oneself
            shift = np.argmin(d, axis=0)                             # (A, n)
            dbest = np.take_along_axis(d, shift[None], axis=0)[0]
            cand = np.argpartition(dbest, k - 1, axis=1)[:, :k]     # (A, k)
            sh = np.take_along_axis(shift, cand, axis=1).ravel()
            r2 = np.repeat(tg, k)
            angle, dist, alpha = refine_rotation(g[r2], known[r2], turn_g, turn_k, sh,
                                                 mo[0, np.repeat(rows, k), 0], params.min_gain,
                                                 params.substeps, rows=cand.ravel())
            _count(stats, len(tg) * (n - 1), len(r2), n_phi, params.substeps)
            vals, filled, fconf = _blend(
                grid, turn_t, turn_k, cand, conf[cand], angle.reshape(-1, k),
                dist.reshape(-1, k), alpha.reshape(-1, k), c[tg], c[cand], holes[tg], params)
            if filled.any():
                n_filled += int(filled.sum())
                new_tables[tg] = np.where(filled, vals, tables[tg])
                new_known[tg] |= filled
                synthesized[tg] |= filled
                got = np.isfinite(fconf) & filled.reshape(len(tg), -1).any(1)
                new_conf[tg[got]] = np.minimum(conf[tg[got]], fconf[got])
        tables[:], known[:], conf[:] = new_tables, new_known, new_conf
        stats["rounds"] = stats.get("rounds", 0) + 1
        bar.update(1)
        if n_filled <= params.min_progress * holes.sum():
            break
    bar.close()
    return synthesized


# -- the accelerated search's pieces --------------------------------------------------------
def _band_sums(a, n: int, bands: int, axis: int):
    """Sums of ``a`` over ``bands`` equal runs of its ``n`` entries along ``axis``."""
    return np.add.reduceat(a, np.linspace(0, n, bands + 1).astype(int)[:-1], axis=axis)


def _unit_descriptors(pooled) -> np.ndarray:
    """(T, ...) pooled values flattened per texel and scaled to unit L2 norm, float32."""
    pooled = pooled.reshape(len(pooled), -1)
    return (pooled / np.maximum(np.linalg.norm(pooled, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def ndf_descriptors(grid: NDFGrid, g, bands: int = 4, sectors: int = 8) -> np.ndarray:
    """NDF shape features subsampled to bands × sectors (= 32) block means, unit L2."""
    return _unit_descriptors(_band_sums(_band_sums(g, grid.n_theta, bands, 1), grid.n_phi, sectors, 2))


def _chunks(n, size):
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def _descriptors_all(grid, tables, observed, params, progress):
    n = len(tables)
    desc = np.empty((n, 32), np.float32)
    for a, b in tqdm(_chunks(n, params.chunk), desc="descriptors", disable=not progress,
                     leave=False):
        g, _ = shape_features(tables[a:b], observed[a:b])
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
    for a, b in _chunks(n, 65536):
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


def _state_fingerprint(tables, observed, params, n_clusters, seed):
    """What a resumed run must share with the interrupted one: sizes, parameters and a
    cheap checksum of 64 texels spread over the input."""
    probe = np.linspace(0, len(tables) - 1, min(64, len(tables))).astype(int)
    check = (float(np.sum(np.asarray(tables[probe], np.float64))),
             int(np.sum(np.asarray(observed[probe]))))
    return {"texels": int(len(tables)), "params": asdict(params), "checksum": list(check),
            "n_clusters": int(n_clusters), "seed": int(seed)}


def _outputs(workdir, n, grid):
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
        return np.lib.format.open_memmap(p, mode="w+", dtype=dtype, shape=shp)
    return (mm("tables", np.float32, shape), mm("synthesized", bool, shape),
            mm("confidence", np.float32, (n,)), mm("complete", bool, (n,)))


# -- the entry point ---------------------------------------------------------------------------
def synthesize(grid: NDFGrid, tables, observed, *, method: str = "accelerated",
               min_overlap: float = 0.3, n_clusters: int | None = None,
               progress: bool = True, seed: int = 0, workdir=None,
               **tuning) -> SynthesisResult:
    """Complete the partial NDFs ``tables`` (T, n_theta, n_phi), meaningful where
    ``observed`` (bool, same shape), by example-based microfacet synthesis (docs/method.md §6).

    ``method``: "accelerated" (clustering + approximate nearest neighbours) or "brute"
    (the reference, for small inputs). ``min_overlap``: minimum overlap of two masks, as a
    fraction of the target's known bins (< 1) or a bin count (≥ 1). ``n_clusters``: k-means
    centres (default :func:`default_clusters`). ``workdir``: keep outputs there as .npy
    memory maps and resume an interrupted run. Further keywords set
    :class:`SynthesisParams` fields. Tables are returned in each texel's input scale.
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
        synth = _grow(grid, work, known, conf, reach, params, stats, progress)
        _finish(grid, 0, n, work, known, synth, conf, reach, params, out_tables, out_synth,
                out_conf, out_complete)
        stats["time_total_s"] = time.perf_counter() - t0
    else:
        n_clusters = default_clusters(n) if n_clusters is None else int(n_clusters)
        _accelerated(grid, tables, observed, reach, params, stats, n_clusters, seed,
                     progress, workdir, out_tables, out_synth, out_conf, out_complete)
        stats["time_total_s"] = time.perf_counter() - t0
    stats["complete_fraction"] = float(np.mean(out_complete))
    stats["confidence_mean"] = float(np.mean(out_conf))
    return SynthesisResult(out_tables, out_synth, out_conf, out_complete, stats)


def _finish(grid, a, b, work, known, synth, conf, reach, params, out_tables, out_synth,
            out_conf, out_complete):
    """Write texels a:b: the fallback for what synthesis could not reach, the masks, the
    completeness and the confidence = (quality of the fills, ``conf``) × (share of the
    texel's unobserved, reachable bins that synthesis filled, counting the tolerated
    ``complete_tolerance`` of the reachable bins as filled: the rim of the reachable
    rings is seen only at some azimuths and no rotation reaches it)."""
    # outside the reachable rings only the tail continues the NDF, except where observed
    fallback_fill(grid, work, known & reach[None, :, None], out=out_tables[a:b])
    rim = ~reach[None, :, None] & known
    out_tables[a:b] = np.where(rim, work, out_tables[a:b])
    out_synth[a:b] = synth
    n = len(work)
    n_reach = max(int(reach.sum()) * grid.n_phi, 1)
    r = reach[None, :, None]
    known_frac = (known & r).reshape(n, -1).sum(1) / n_reach
    unobserved = ((~known | synth) & r).reshape(n, -1).sum(1)
    filled = (synth & r).reshape(n, -1).sum(1)
    share = np.minimum(1.0, (filled + params.complete_tolerance * n_reach)
                       / np.maximum(unobserved, 1))
    out_conf[a:b] = np.clip(conf * share, 0.0, 1.0)
    out_complete[a:b] = known_frac >= 1.0 - params.complete_tolerance


def _accelerated(grid, tables, observed, reach, params, stats, n_clusters, seed, progress,
                 workdir, out_tables, out_synth, out_conf, out_complete):
    from sklearn.neighbors import NearestNeighbors

    n = len(tables)
    n_phi = grid.n_phi
    fp = _state_fingerprint(tables, observed, params, n_clusters, seed)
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
        rep_conf = np.ones(len(rep_idx))
        _grow(grid, rep_tables, rep_known, rep_conf, reach, params, stats, progress,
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
    chunks = _chunks(n, params.chunk)
    start = int(state.get("chunks_done", 0))
    for ci in tqdm(range(start, len(chunks)), desc="synthesis", disable=not progress,
                   initial=start, total=len(chunks)):
        a, b = chunks[ci]
        work = np.asarray(tables[a:b], dtype=np.float32).copy()
        known = np.asarray(observed[a:b], dtype=bool).copy()
        g, c = shape_features(work, known)
        ts = TargetSpectra(g[:, reach], known[:, reach])
        own = slot[labels[a:b]]
        cand = nn.kneighbors(desc[a:b], return_distance=False)
        has_own = (cand == own[:, None]).any(1)
        cand[~has_own, -1] = own[~has_own]
        mo = _min_overlap(params, ts.count)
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
        _count(stats, (b - a) * n_cand, cand.size, n_phi, params.substeps)
        holes = ~known & reach[None, :, None]
        conf = np.ones(b - a)
        vals, filled, fconf = _blend(grid, turn_t, turn_k, cand, rep_conf[cand],
                                     angle, dist, alpha, c, rep_c[cand], holes, params)
        work = np.where(filled, vals, work)
        known |= filled
        got = np.isfinite(fconf) & filled.reshape(b - a, -1).any(1)
        conf[got] = fconf[got]
        _finish(grid, a, b, work, known, filled, conf, reach, params, out_tables, out_synth,
                out_conf, out_complete)
        if state_path is not None:
            for arr in (out_tables, out_synth, out_conf, out_complete):
                arr.flush()
            state["chunks_done"] = ci + 1
            _save_state(state_path, state)
    stats["time_texels_s"] = time.perf_counter() - t


def _save_state(path, state):
    write_atomic(path, lambda f: f.write(json.dumps(state).encode()))


# -- the dictionary of canonical NDFs (material.py: D_x(h) = D_index(R_z(−angle) h)) ----------
def _rotation_invariant_descriptors(grid, g, bands: int = 8, harmonics: int = 4):
    """|φ-spectrum| of the shape features, harmonics 0..3 pooled over 8 θ bands: 32 values
    that a rotation about n leaves unchanged (a cyclic shift only turns the phases)."""
    spec = np.abs(scipy.fft.rfft(g, axis=-1))[..., :harmonics]
    return _unit_descriptors(_band_sums(spec, grid.n_theta, bands, 1))


def to_dictionary(grid: NDFGrid, tables, *, n_atoms: int = 8, seed: int = 0,
                  chunk: int = 8192, progress: bool = False):
    """Compress completed tables (T, n_theta, n_phi) into ``n_atoms`` canonical NDFs and a
    per-texel index and rotation, in the material convention: D_x ≈ NDFGrid.rotate(
    canonical[index[x]], rotation[x]) up to scale (canonical tables are normalised,
    docs/method.md §2; the scale is k_s's).

    Texels are clustered (MiniBatchKMeans) on rotation-invariant descriptors; each texel is
    aligned to its cluster's most central member by the same rotation search as synthesis
    (FFT over shifts + sub-bin refinement), and each canonical NDF is the mean of its
    members turned back by their angles. Returns (canonical (K, nt, nφ) float32,
    index (T,) int64, rotation (T,) float32 radians in [0, 2π)).
    """
    n = len(tables)
    full = np.ones((1,) + grid.shape, bool)
    desc = np.empty((n, 32), np.float32)
    for a, b in _chunks(n, chunk):
        g, _ = shape_features(tables[a:b], np.broadcast_to(full, (b - a,) + grid.shape))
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
    for a, b in tqdm(_chunks(n, chunk), desc="dictionary", disable=not progress, leave=False):
        known = np.broadcast_to(full, (b - a,) + grid.shape)
        d = np.asarray(tables[a:b], np.float32)
        g, _ = shape_features(d, known)
        ts = TargetSpectra(g, known)
        idx = index[a:b]
        st = correlations_paired(ts, ref_spec.take(idx), grid.n_phi)
        dist = integer_distances(st, 1.0, grid.size, 0)
        sh = np.argmin(dist, axis=0)
        angle, _, _ = refine_rotation(g, known, ref_turn_g, ref_turn_m, sh, 1.0, 0, rows=idx)
        rotation[a:b] = angle
        back = grid.normalise(grid.rotate(d, -angle))
        np.add.at(canonical, idx, back)
        counts += np.bincount(idx, minlength=len(ref_idx))
    canonical = grid.normalise(canonical / np.maximum(counts, 1)[:, None, None])
    return canonical.astype(np.float32), index.astype(np.int64), rotation


def dictionary_error(grid: NDFGrid, tables, canonical, index, rotation, chunk: int = 8192):
    """Relative L2 error of the dictionary against the tables, each compared after
    normalisation (so up to scale), all texels pooled."""
    num = den = 0.0
    for a, b in _chunks(len(tables), chunk):
        t = grid.normalise(np.asarray(tables[a:b], np.float64))
        r = grid.rotate(canonical[index[a:b]], rotation[a:b])
        num += float(((r - t) ** 2).sum())
        den += float((t ** 2).sum())
    return float(np.sqrt(num / den))
