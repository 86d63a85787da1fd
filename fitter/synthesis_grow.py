"""Growth rounds of example-based microfacet synthesis (docs/method.md §6): the tuning
(:class:`SynthesisParams`), the blend of a texel's matches into its holes
(:func:`blend`), the brute-force rounds over an in-memory set (:func:`grow`) and the
writing of finished texels with their fallback and confidence (:func:`finish_texels`).
Both modes of :func:`fitter.synthesis.synthesize` are built from these.

Completion (:func:`grow`): each incomplete texel takes its ``n_matches`` best (example,
angle) pairs that bring bins it does not know yet, with distance ≤ ``max_distance``,
and fills its holes with their weighted blend, each example rescaled by the fitted
factor and turned with NDFGrid.rotate (the material convention D_x(h) =
D_y(R_z(−angle) h)). Filled bins become known, so completed texels are better examples
in the next round; rounds repeat until every texel is complete or nothing improves.
A ring of the hemisphere that no texel observed cannot be reached by any rotation about
n (rotation keeps θ_h); such rings are left to :func:`fitter.fallback.fallback_fill` and
do not count against completeness.

Confidence. A fill's confidence is exp(−d/``confidence_scale``) times that of the
example it came from (errors propagate through the growth); a texel's confidence is the
lowest over its fills times the share of its unobserved (reachable) bins that synthesis
filled. A texel whose NDF has no good example elsewhere gets no fill
(d > max_distance), stays incomplete and is reported with low confidence rather than
silently filled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from microfacet.grid import NDFGrid

from .fallback import fallback_fill
from .synthesis_match import (FEATURE_POWER, SUBSTEPS, ExampleSpectra, TargetSpectra,
                              Turnable, correlations_all, integer_distances,
                              refine_rotation, rotate_masks, rotate_tables, shape_features)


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


# -- blending the matches -----------------------------------------------------------------
def blend(grid, ex_tables: Turnable, ex_known: Turnable, ex_rows, ex_conf, angle, dist,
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


def min_overlap_bins(params, count):
    """Least overlap (bins) per target with ``count`` known bins: ``params.min_overlap``
    as a fraction (< 1, but never under 8 bins) or as a bin count (≥ 1)."""
    mo = params.min_overlap
    return np.maximum(mo * count, 8.0) if mo < 1 else np.full(count.shape, float(mo))


def count_evaluations(stats, pairs, refined, n_phi, substeps):
    """Add to ``stats`` the NDF-to-NDF distances (one per pair, every rotation at once)
    and the rotations they evaluated (n_φ shifts per pair, 2 × ``substeps`` per refinement)."""
    stats["distance_evaluations"] += int(pairs)
    stats["rotations_evaluated"] += int(pairs) * n_phi + int(refined) * 2 * substeps


# -- growing: every incomplete texel against every texel, round after round ----------------
def grow(grid: NDFGrid, tables, known, conf, reach, params: SynthesisParams, stats,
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
            mo = min_overlap_bins(params, ts.count)[None, :, None]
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
            count_evaluations(stats, len(tg) * (n - 1), len(r2), n_phi, params.substeps)
            vals, filled, fconf = blend(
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


# -- writing finished texels --------------------------------------------------------------
def finish_texels(grid, a, b, work, known, synth, conf, reach, params, out_tables, out_synth,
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
