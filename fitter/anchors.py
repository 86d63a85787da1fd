"""Anchor texels: the partial fit's rounds in full on a sparse grid of texels, the others
starting from their anchor's converged state (docs/fitting.md, "Anchor texels").

The rounds of :class:`fitter.partial.PartialNDFFit` spend most of a texel's time finding
things that change slowly over the surface: the lobe count, η's basin, σ's tables, a_d's
split from the lobe's tails. With ``anchor_stride`` s > 1, the texels at rows and columns
divisible by s (the anchors) are fitted as before; every other texel (a follower) takes
its nearest anchor's η, lobe count, held-albedo choice, tables (for σ) and prior (the
warm start), and runs the last round only: the σ/D iteration at that η until its own
tables settle. Its samples still decide its own table, k_s, a_d and held-out choice;
with several cameras, its own joint fit still gives η where it determines η.
"""
from __future__ import annotations

import numpy as np

from .chunk_state import ChunkInputs, Round, Start
from .diffuse import BROAD_LOBE, initial_diffuse, percentile_diffuse
from .joint_lobe import measured_eta
from .prior import LobeFit, lobe_axes
from .quality import eta_at_bound
from .samples import TexelSamples

#: The stride of the anchors' grid that ``fit-material fit`` uses (``--anchor-stride``).
ANCHOR_STRIDE = 4
#: A follower keeps its anchor's state only where its prior's misfit is within this
#: factor of the anchor's, either way; otherwise it is not of its anchor's material (a
#: pattern finer than the anchors' grid, or an edge) and it is fitted in full. Texels of
#: one material fall within a factor of 0.65-1.13 of their anchor's (docs/fitting.md).
FOLLOW_MISFIT = 2.0


def check_stride(stride) -> None:
    """The anchors' stride is a positive integer (1: no anchors), else ValueError; checked
    by :func:`fitter.pipeline.fit_capture` before any image is read, and by the fit."""
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ValueError(f"anchor_stride must be a positive integer, got {stride!r}")


def fit_anchored(fit, s: TexelSamples, index, texel: dict):
    """Fit the chunk ``s`` (its texels ``index`` in ``fit``'s arrays, its per-texel options
    ``texel``) by :class:`~fitter.partial.PartialNDFFit` ``fit``'s rounds at its anchors and
    one round from them at its followers; the tables' changes, or None where the chunk
    has no followers (then it is fitted as usual). An anchor leads where it has a fit and,
    unless ``fit.anchor_pooled_eta`` (η is pooled afterwards, so an anchor's η is one
    sample of its material's, its end of the range included), where its η did not run to
    an end of the search range (the data did not fix it there, and the range's end is
    often a wrong basin, which would spread to its followers). The followers of the
    others, and those unlike their anchor (FOLLOW_MISFIT), are fitted in full."""
    anchors, followers, near = anchor_texels(s.rows, s.cols, fit.anchor_stride)
    if followers.size == 0:
        return None
    sa = s.subset(anchors)
    ca = fit._prepare(sa, None)
    rounds = fit._rounds(sa, ca, texel)
    fit._store(index[anchors], sa, ca, rounds[-1])
    changes = [r.changes for r in rounds]
    leads = ca.ok & (fit.anchor_pooled_eta | ~eta_at_bound(fit.eta_[index[anchors]]))
    follow = leads[near]
    own = followers[~follow]
    if follow.any():
        last, alien = _follow(fit, s, index, followers[follow], near[follow], ca, rounds[-1])
        changes.append(last)
        own = np.sort(np.concatenate([own, followers[follow][alien]]))
    if own.size:
        so = s.subset(own)
        co = fit._prepare(so, None)
        again = fit._rounds(so, co, texel)
        fit._store(index[own], so, co, again[-1])
        changes += [r.changes for r in again]
    fit.phase_histories_.append(changes)
    return np.concatenate(changes)


def _follow(fit, s: TexelSamples, index, led, near, ca: ChunkInputs, anchor: Round):
    """The round of the followers ``led`` of ``s`` (their anchors ``near``) from the anchors'
    last round ``anchor`` (their inputs ``ca``), stored; its changes and the followers
    unlike their anchor (FOLLOW_MISFIT). Its own function so that the followers' inputs
    are freed before the texels fitted in full are prepared."""
    sf = s.subset(led)
    cf = fit._prepare(sf, None)
    low = percentile_diffuse(ca.rho, ca.valid, fit.diffuse_percentile)
    last = fit._round(cf, follower_start(sf, cf, anchor, low, near, fit.diffuse_percentile,
                                         fit.diffuse_start == "ggx"))
    fit._store(index[led], sf, cf, last)
    ratio = last.lobe.residual / np.maximum(anchor.lobe.residual[near], 1e-300)
    alien = ~((ratio <= FOLLOW_MISFIT) & (ratio >= 1.0 / FOLLOW_MISFIT)) & cf.ok
    fit.followed_[index[led]] = ~alien & cf.ok
    return last.changes, alien


def anchor_texels(rows, cols, stride: int):
    """Anchors and followers of a chunk's texels at (``rows``, ``cols``) (N,): indices
    of the anchors (rows and columns divisible by ``stride``), of the followers, and for
    each follower the place of its anchor among the anchors (the one whose cell it lies
    in; the nearest one where that is in another chunk). No anchors: every texel is one."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    anchor = (rows % stride == 0) & (cols % stride == 0)
    if not anchor.any():
        return np.arange(rows.size), np.zeros(0, np.int64), np.zeros(0, np.int64)
    a, f = np.flatnonzero(anchor), np.flatnonzero(~anchor)
    width = int(cols.max()) + 1
    keys = rows[a] * width + cols[a]
    order = np.argsort(keys, kind="stable")
    corner = (rows[f] // stride * stride) * width + cols[f] // stride * stride
    near = order[np.minimum(np.searchsorted(keys[order], corner), a.size - 1)]
    lost = np.flatnonzero(keys[near] != corner)                # the corner is in another chunk
    if lost.size:
        d2 = (rows[f[lost], None] - rows[None, a]) ** 2 + (cols[f[lost], None] - cols[None, a]) ** 2
        near[lost] = np.argmin(d2, axis=1)
    return a, f, near


def follower_start(s: TexelSamples, c: ChunkInputs, anchor: Round, anchor_low, near,
                   percentile: float, use_ggx: bool) -> Start:
    """The start of the followers ``s`` (inputs ``c``) from their anchors' last round
    (``near``: each follower's anchor). a_d/π: where the anchor's prior is a single lobe
    (and ``use_ggx``), the follower's own GGX albedo, as the full fit restarts single-lobe
    texels (:func:`fitter.diffuse.initial_diffuse`: where a_d's fixed point is flat, the
    start decides it); elsewhere the anchor's, scaled by the ratio of the two texels'
    low ``percentile`` of ρ (``anchor_low`` (A, 3): the anchors'), which the iteration
    then moves. A follower whose anchor holds its albedo at the GGX fit's
    (:func:`fitter.diffuse.hold_broad`) holds its own GGX albedo (held ones are single)."""
    st = anchor.start
    hold = st.hold[near]
    own = percentile_diffuse(c.rho, c.valid, percentile)
    at_anchor = anchor_low[near]
    ratio = np.where(at_anchor > 0, own / np.maximum(at_anchor, 1e-300), 1.0)
    scaled = np.where(at_anchor > 0, anchor.diffuse[near] * ratio, own)
    lobe = anchor.lobe.subset(near)
    eta = measured_eta(c, st.eta[near])
    diffuse, ggx = initial_diffuse(s, c.rho, c.valid, lobe.lobe_counts() == 1, np.full(scaled.shape, np.nan),
                                   scaled, use_ggx=use_ggx, fitted=c.joint,        # held texels are single
                                   ggx_start=ggx_start(lobe, eta))
    counts = None if st.counts is None else st.counts[near]
    tables = anchor.tables[near]
    return Start(eta, counts, ggx, hold, diffuse, tables, lobe, tables,
                 sigma=c.sigma(anchor.tables, rows=near))      # one GEMM row per anchor, not per follower


def ggx_start(lobe: LobeFit, eta):
    """θ (N, 4) of :class:`fitter.ggx_baseline.AnisotropicGGX` at the first of ``lobe``'s lobes
    in GGX form (:func:`fitter.prior.lobe_axes`) and ``eta`` (N,): where that lobe is the
    anchor's converged single lobe, a start for a follower's GGX fit close to its own, so
    that its Levenberg–Marquardt needs no grid search (40 % of that fit's time). NaN
    (the grid search) where the lobe is broader than BROAD_LOBE: there the GGX fit's
    split of lobe and a_d is flat, its start decides it, and a start from the anchor's
    lobe cost paper seen by one camera 0.1 dB in its novel views (docs/benchmarks.md)."""
    au, av, psi = lobe_axes(lobe.beta[:, 0])
    theta = np.column_stack([np.log(au), np.log(av), psi, np.log(np.maximum(eta - 1.0, 1e-6))])
    return np.where((np.sqrt(au * av) > BROAD_LOBE)[:, None], np.nan, theta)

