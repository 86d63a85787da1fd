"""Per-texel partial NDFs, k_s, η and albedo from BRDF samples (docs/method.md §5).

:class:`PartialNDFFit` follows docs/method.md §5 step by step, vectorised over a chunk of
texels (matrix products and ``bincount`` scatters, no Python loop per texel):

1. BRDF samples ρ_q come from :mod:`fitter.samples`.
2. Diffuse: a_d/π from a low percentile of ρ_q (or a GGX fit), then the median of
   ρ_q − (predicted specular) over the dimmest samples (:mod:`fitter.diffuse`).
3. Specular: ρ_s = ρ − a_d/π, reduced to luminance Y (Rec. 709 weights) for the NDF;
   its RGB ratio gives the colour of k_s.
4. Half vectors h_q; each sample estimates P(h_q) = k_s F̂ D(h_q) = 4 Y_q σ(i_q) σ(o)
   (σ = 1 on the first pass). Dividing by F̂(i_q·h_q; η) leaves E_q = k_s D(h_q). The
   *ratio* of E_q to the shape prior (:mod:`fitter.prior`) is splatted into the grid and
   filled by push-pull inside the observed region (:mod:`fitter.splat`); the table is
   prior × ratio.
5. Iterate: σ(i_q), σ(o) from the current D, exactly as :class:`microfacet.brdf.BRDF`
   renders (:mod:`fitter.sigma`), re-estimate, until the table changes by less than ``tol``.
6. k_s = ∫ P(h) (h·n) dω over the completed table; D = P / k_s.
7. η: the largest η within ETA_TOLERANCE of the prior's best misfit above the noise floor,
   over ops.ETA_FIT_RANGE (:mod:`fitter.eta_search`); or given (``eta``: pooled by
   :mod:`fitter.eta_pool`); or, with several cameras, the joint fit's where it determines
   η (:mod:`fitter.joint_lobe`).
8. A texel whose lobe predicts its held-out samples better than its table takes the
   lobe (:mod:`fitter.validation`).

Rounds: round 0 at η = ETA_START, then ``eta_rounds`` times an η search and the iteration
at that η, each from a :class:`~fitter.chunk_state.Start` to a :class:`~fitter.chunk_state.Round`;
with ``anchor_stride``, in full only at anchor texels (:mod:`fitter.anchors`). :func:`fitter.refit.refit`
takes σ and the unobserved bins from the tables that synthesis (§6) completed.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np

from microfacet import ops
from microfacet.grid import DEFAULT_GRID, NDFGrid
from microfacet.radiometry import unit

from . import lobe_kernels
from .anchors import check_stride, fit_anchored
from .baseline_kernels import fresnel_at_samples
from .chunk_state import ChunkInputs, Round, Start, per_texel_options
from .diffuse import hold_broad, initial_diffuse, prior_diffuse, specular_chroma, specular_part
from .eta_search import ETA_TOLERANCE, eta_candidates, prior_misfits, search_eta
from .prior import LobeFit, bin_features, fit_prior, noise_misfit, signal_weight, slopes
from .quality import relative_residual
from .samples import TexelSamples
from .sigma import SigmaLookup
from .splat import FILL_RASTER, Splat, observed_region, splat_and_fill
from .splat_kernels import transposed
from .joint_lobe import chunk_joint_fit, measured_eta
from .validation import JOINT, TABLE, held_out_choice, lobe_ratio, sample_folds

#: η held during round 0 (a common dielectric).
ETA_START = 1.5
#: The refit's iteration (from 0) whose lobe counts (``lobes="auto"``) it holds until it
#: converges, then stops only where a fresh choice keeps them: its second, whose σ comes
#: from its own first tables (docs/fitting.md, "The refit holds η").
REFIT_COUNT_AT = 1


class PartialNDFFit:
    """Fit partial per-texel NDFs, k_s, η and albedo to samples (docs/method.md §5).

    Parameters
    ----------
    grid : NDFGrid
        The NDF layout.
    max_iter, tol : int, float
        The σ/D fixed-point iteration of each round: at most ``max_iter`` iterations,
        stopping when the mean relative L2 change of the tables falls below ``tol``.
    diffuse_percentile, n_eta, chunk : float, int, int
        Percentile of ρ for the first diffuse estimate; η candidates of the coarse
        search; texels processed at once.
    raster, close : int
        The observed region (:func:`fitter.splat.observed_region`).
    init : None or array
        σ's starting tables (nt, nphi) or (N, nt, nphi); None: σ = 1 first (§5.4).
    eta : None, float or (N,) array
        Fixes η (one value, or one per texel) instead of fitting it.
    joint_texels : None or (N,) bool array
        With a fixed ``eta`` and several cameras: the texels whose joint GGX fit, at that
        η, is a candidate of step 8 (the pipeline's refit gives those whose own joint fit
        determined η); None: no joint fit at a fixed η.
    held_albedo : None or (N, 3) array
        a_d held through the fit where a row is finite (NaN: fitted). The pipeline's
        refit gives the partial fit's a_d where that fit held it at the GGX albedo
        (``albedo_held_``, :func:`fitter.diffuse.hold_broad`), which a refit of one round
        would not do again.
    min_samples : int
        Valid samples a texel needs to be fitted.
    lobes : int or "auto"
        Lobes in the shape prior: 1 for single-lobe materials, 2 for satin-like ones,
        or "auto": 1 or 2 per texel, chosen by misfit at the end of round 0 and then held.
    sweeps, warm_sweeps, dim_fraction, eta_rounds : int, int, float, int
        The prior's EM rounds (cold / warm-started); the fraction of the samples (the
        dimmest) used for a_d; η searches, each followed by the iteration at that η.
    diffuse : {"prior", "percentile"}
        "prior": a_d from the prior's residual (docs/method.md §5.2 made exact);
        "percentile": the paper's low percentile only (biased high by the lobe's tails).
    eta_tolerance : float
        The misfit tolerance of the η choice (ETA_TOLERANCE; 0 = best fit).
    eta_misfit : bool
        Also record each texel's misfit on the common η grid, for :mod:`fitter.eta_pool`.
    diffuse_start : {"ggx", "percentile"}
        The first a_d of single-lobe texels (:func:`fitter.diffuse.initial_diffuse`;
        with "auto" lobes, set when the count is chosen).
    lobe_fallback : bool
        Step 8: texels whose lobe predicts their held-out samples better take it.
    anchor_stride, anchor_pooled_eta : int, bool
        > 1: the rounds in full only where row and column are multiples of it, one round
        from there elsewhere (:func:`fitter.anchors.fit_anchored`); 1: every texel in full.
        ``anchor_pooled_eta``: η is pooled afterwards, so anchors lead whatever their η.
    progress : bool
        Show a progress bar over the chunks.

    Attributes
    ----------
    tables_ : (N, nt, nphi) float32
        Normalised D, with the fallback lobe in unobserved bins.
    observed_, sampled_ : (N, nt, nphi) bool
        Bins in the observed region; bins that hold samples.
    ks_, eta_, albedo_, ok_ : (N, 3), (N,), (N, 3), (N,) bool
        The texel's parameters; ``ok_``: it had enough samples.
    lobe_, lobe_count_ : (N, K, 6), (N,)
        Fallback lobe coefficients (of k_s D; K = 2 for "auto"); lobes each texel uses.
    albedo_held_, followed_ : (N,) bool
        The texels whose a_d was held at their GGX albedo (:func:`fitter.diffuse.hold_broad`);
        that kept their anchor's state (``anchor_stride``).
    history_ : array
        Mean relative change of the tables per iteration (all rounds in sequence).
    phase_histories_ : list
        The same per chunk and per round (round 0 at η = ETA_START, then after each η
        search).
    n_iter_, residual_ : int, (N,)
        Iterations run (max over chunks); the relative residual on each texel's samples
        (:func:`fitter.quality.relative_residual`).
    eta_misfit_ : (N, n_eta)
        With ``eta_misfit``: the misfit at each η of :func:`~fitter.eta_search.eta_candidates`.
    parametric_, joint_ : (N,) bool
        The texels that took a parametric lobe (step 8); of those, the texels that took
        their joint GGX fit (:mod:`fitter.joint_lobe`).
    eta_determined_ : (N,) bool
        The texels for which the joint fit was a candidate: with a free η, those whose
        joint fit determined η (:func:`fitter.joint_lobe.eta_determined`); with a fixed
        one, ``joint_texels``.
    """

    def __init__(self, grid: NDFGrid = DEFAULT_GRID, max_iter: int = 30, tol: float = 1e-4,
                 diffuse_percentile: float = 5.0, n_eta: int = 16, chunk: int = 2048,
                 raster: int = 32, close: int = 1, init=None, eta=None, joint_texels=None,
                 held_albedo=None, min_samples: int = 16,
                 lobes: int | str = 1, sweeps: int = 10, warm_sweeps: int = 6,
                 dim_fraction: float = 0.25, eta_rounds: int = 2, diffuse: str = "prior",
                 eta_tolerance: float = ETA_TOLERANCE, eta_misfit: bool = False,
                 diffuse_start: str = "ggx", lobe_fallback: bool = True, anchor_stride: int = 1,
                 anchor_pooled_eta: bool = False, progress: bool = False):
        self.grid, self.max_iter, self.tol = grid, max_iter, tol
        self.diffuse_percentile, self.n_eta, self.chunk = diffuse_percentile, n_eta, chunk
        self.raster, self.close, self.init, self.eta = raster, close, init, eta
        self.joint_texels, self.held_albedo = joint_texels, held_albedo
        self.min_samples, self.lobes = min_samples, lobes
        self.sweeps, self.warm_sweeps = sweeps, warm_sweeps
        self.dim_fraction, self.eta_rounds, self.diffuse = dim_fraction, eta_rounds, diffuse
        self.eta_tolerance, self.eta_misfit = eta_tolerance, eta_misfit
        self.diffuse_start, self.lobe_fallback, self.progress = diffuse_start, lobe_fallback, progress
        self.anchor_stride, self.anchor_pooled_eta = anchor_stride, anchor_pooled_eta

    def _validate(self):
        if not (isinstance(self.max_iter, (int, np.integer)) and self.max_iter >= 1):
            raise ValueError(f"max_iter must be a positive integer, got {self.max_iter!r}")
        if self.lobes != "auto" and not (isinstance(self.lobes, (int, np.integer)) and self.lobes >= 1):
            raise ValueError(f"lobes must be a positive integer or 'auto', got {self.lobes!r}")
        check_stride(self.anchor_stride)
        if self.diffuse not in ("prior", "percentile"):
            raise ValueError(f"diffuse must be 'prior' or 'percentile', got {self.diffuse!r}")
        if self.diffuse_start not in ("ggx", "percentile"):
            raise ValueError(f"diffuse_start must be 'ggx' or 'percentile', got {self.diffuse_start!r}")

    # -- public -------------------------------------------------------------------------
    def fit(self, samples: TexelSamples, base_tables=None) -> PartialNDFFit:
        """Fit every texel of ``samples``.

        Parameters
        ----------
        samples : TexelSamples
            BRDF samples of N texels (:mod:`fitter.samples`).
        base_tables : None or (N, nt, nphi) array
            Completed tables: σ starts from them and they replace the lobe in the
            unobserved bins (used by :func:`fitter.refit.refit`).

        Returns
        -------
        PartialNDFFit
            ``self``, with the attributes of the class docstring.
        """
        self._validate()
        n = samples.n_texels
        g = self.grid
        self.tables_ = np.empty((n, *g.shape), np.float32)
        self.observed_, self.sampled_ = np.zeros((n, *g.shape), bool), np.zeros((n, *g.shape), bool)
        self.ks_, self.albedo_ = np.zeros((n, 3)), np.zeros((n, 3))
        self.eta_, self.ok_ = np.zeros(n), np.zeros(n, bool)
        self.lobe_ = np.zeros((n, 2 if self.lobes == "auto" else self.lobes, 6))
        self.lobe_count_ = np.zeros(n, np.int64)
        self.residual_, self.parametric_, self.joint_ = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool)
        self.eta_determined_, self.albedo_held_ = np.zeros(n, bool), np.zeros(n, bool)
        self.followed_ = np.zeros(n, bool)
        self.eta_misfit_ = np.zeros((n, self.n_eta if self.eta_misfit else 0))
        histories, self.phase_histories_ = [], []
        per_texel = per_texel_options(self, n)
        starts = range(0, n, self.chunk)
        if self.progress:
            from tqdm import tqdm
            starts = tqdm(starts, desc="fitting texels", unit="chunk", leave=False)
        for a in starts:
            sel = slice(a, min(a + self.chunk, n))
            base = None if base_tables is None else np.asarray(base_tables)[sel]
            histories.append(self._fit_chunk(samples.subset(sel), sel, base,
                                             {k: None if v is None else v[sel] for k, v in per_texel.items()}))
        m = max(len(h) for h in histories)
        w = np.array([min(self.chunk, n - a) for a in range(0, n, self.chunk)], float)
        padded = np.array([np.pad(h, (0, m - len(h))) for h in histories])
        self.history_ = (w @ padded) / w.sum()
        self.n_iter_ = m
        return self

    # -- one chunk ------------------------------------------------------------------------
    def _fit_chunk(self, s: TexelSamples, sel, base_tables, texel: dict):
        """Rounds of [η search (except in round 0), then the σ/D fixed-point iteration at
        that η until the tables change by less than ``tol``]. η is held during each
        iteration: searching it while σ, a_d and the lobes are still moving lets the
        search wander into wrong (η, lobe) basins. ``texel``: the chunk's per-texel
        options (:func:`fitter.chunk_state.per_texel_options`)."""
        fixed_eta = texel["eta"]
        changes = (fit_anchored(self, s, np.arange(sel.start, sel.stop), texel) if self.anchor_stride > 1
                   and fixed_eta is None and base_tables is None and texel["held_albedo"] is None else None)
        if changes is not None:
            return changes
        c = self._prepare(s, base_tables, fixed_eta, texel["joint_texels"])
        rounds = self._rounds(s, c, texel)
        self._store(sel, s, c, rounds[-1])
        self.phase_histories_.append([r.changes for r in rounds])
        return np.concatenate([r.changes for r in rounds])

    def _rounds(self, s: TexelSamples, c: ChunkInputs, texel: dict) -> list:
        """Round 0 and the rounds after each η search (none at a fixed η)."""
        rounds = [self._round(c, self._first_start(s, c, texel))]
        for k in range(0 if texel["eta"] is not None else self.eta_rounds):
            rounds.append(self._round(c, self._next_start(s, c, rounds[-1], first=(k == 0))))
        return rounds

    def _prepare(self, s: TexelSamples, base_tables, fixed_eta=None, joint_texels=None) -> ChunkInputs:
        """The chunk's inputs; a sample counts where it and its half vector lie above the
        surface."""
        g = self.grid
        wi, wo = s.wi.astype(np.float64), s.wo.astype(np.float64)
        wo = wo[None] if wo.ndim == 2 else wo                     # one view, or one per sample
        h = unit(wi + wo)                                         # docs/method.md §1
        cos_d = np.sum(wi * h, axis=-1)
        valid = s.valid & (wi[..., 2] > 0) & (h[..., 2] > 0)
        h_t = np.ascontiguousarray(h.transpose(1, 0, 2))                   # texel-major
        slopes_t, cos4 = slopes(h_t)
        splat = Splat.on_grid(g, h_t)
        joint, candidates = chunk_joint_fit(s, valid, fixed_eta, joint_texels)
        return ChunkInputs(
            rho=s.rho.astype(np.float64), valid=valid, cos_d=cos_d, cos_i=np.maximum(wi[..., 2], 0.0),
            slopes_t=np.ascontiguousarray(slopes_t), cos4_t=cos4,
            splat=splat, sigma=SigmaLookup(g, wi, wo),
            region=observed_region(g, h_t, valid, self.raster, self.close),
            sampled=splat.touched(valid), splat_disk=Splat.on_disk(h_t, FILL_RASTER),
            ok=valid.sum(0) >= self.min_samples,
            base=None if base_tables is None else self._normalised(base_tables, s.n_texels),
            folds=sample_folds(valid.shape[0], s.camera), joint=joint, joint_candidates=candidates)

    def _first_start(self, s: TexelSamples, c: ChunkInputs, texel: dict) -> Start:
        """Round 0: η = ETA_START (or the fixed one), σ from ``init`` or the completed
        tables (else σ = 1), the first a_d (``held_albedo`` where given)."""
        n, g, fixed_eta, held = c.ok.size, self.grid, texel["eta"], texel["held_albedo"]
        hold = np.zeros(n, bool) if held is None else ~np.isnan(held).any(-1)
        # At a held η the joint fit is not the free fit a texel's start comes from, so only
        # its candidates take it (the others' start does not depend on their chunk-mates);
        # a held a_d needs no GGX start.
        diffuse, ggx = initial_diffuse(s, c.rho, c.valid, np.full(n, self.lobes == 1) & ~hold,
                                       np.full((n, 3), np.nan), percentile=self.diffuse_percentile,
                                       use_ggx=self.diffuse_start == "ggx", fitted=c.joint,
                                       fitted_texels=None if fixed_eta is None else c.joint_candidates)
        if hold.any():
            diffuse = np.where(hold[:, None], np.nan_to_num(held) / np.pi, diffuse)
        tables = c.base if self.init is None else np.broadcast_to(
            g.normalise(np.asarray(self.init, np.float64).reshape(-1, g.size)), (n, g.size))
        eta = measured_eta(c, np.full(n, ETA_START)) if fixed_eta is None else np.array(fixed_eta, np.float64)
        return Start(eta, None, ggx, hold, diffuse, tables, None, None)

    def _next_start(self, s: TexelSamples, c: ChunkInputs, r: Round, first: bool) -> Start:
        """The round after ``r``: η searched (on a coarse grid after round 0, ``first``)
        with ``r``'s P and E. After round 0 the lobe count is chosen (at η = ETA_START)
        and held, and with ``diffuse`` "prior" single-lobe texels restart from the GGX
        albedo and broad ones hold it (:func:`fitter.diffuse.hold_broad`), P following."""
        counts, ggx, hold, diffuse, p = r.start.counts, r.start.ggx, r.start.hold, r.diffuse, r.p
        if first:
            counts = r.lobe.counts
            if self.diffuse == "prior":
                single = r.lobe.lobe_counts() == 1
                if counts is not None:
                    diffuse, ggx = initial_diffuse(s, c.rho, c.valid, single, ggx, diffuse,
                                                   use_ggx=self.diffuse_start == "ggx", fitted=c.joint)
                broad, free = hold_broad(r.lobe, single, diffuse, ggx)
                hold, diffuse = hold | broad, np.where(hold[:, None], r.diffuse, free)   # held_albedo stays
                _, _, p = _specular(c, diffuse, *r.sigma)
        floor = noise_misfit(r.e, r.prior_s, signal_weight(c.valid, r.e))
        return Start(self._search_eta(c, r, p, counts, floor, first), counts, ggx, hold, diffuse, r.tables,
                     r.lobe, r.tables)

    def _search_eta(self, c: ChunkInputs, r: Round, p, counts, floor, first: bool):
        """η per texel by the rule of :func:`fitter.eta_search.search_eta` (the prior's misfit
        over η from ``r``'s P = ``p``), searched only where the joint fit did not determine
        η; the others take the joint fit's (:func:`fitter.joint_lobe.measured_eta`). Each
        texel's search is its own, so leaving texels out changes nothing for the rest."""
        todo = np.flatnonzero(~c.joint_candidates)
        eta = measured_eta(c, r.start.eta)
        if todo.size == 0:
            return eta
        every = todo.size == c.ok.size          # no copies of the chunk's arrays then
        sub = slice(None) if every else todo
        lobe, cnt = (r.lobe, counts) if every else (r.lobe.subset(todo), None if counts is None else counts[todo])
        eta[todo] = search_eta(lambda e: self._prior(c, e, lobe, cnt, search=True, texels=sub).residual,
                               c.cos_d[:, sub], p[:, sub], r.start.eta[sub], floor[sub], self.n_eta,
                               self.eta_tolerance, coarse=first)
        return eta

    def _round(self, c: ChunkInputs, start: Start) -> Round:
        """The σ/D fixed-point iteration at ``start.eta``, from ``start``."""
        q, n = c.valid.shape
        tables, lobe, diffuse, previous = start.tables, start.lobe, start.diffuse, start.previous
        fres = fresnel_at_samples(c.cos_d, start.eta)                      # η is held
        changes, counts = [], start.counts
        holds = counts is None and c.base is not None and self.lobes == "auto"   # REFIT_COUNT_AT
        for it in range(self.max_iter):
            sigma = ((np.ones((q, n)), np.ones((1, n))) if tables is None else
                     start.sigma if it == 0 and start.sigma is not None else c.sigma(tables))
            spec, y, p = _specular(c, diffuse, *sigma)
            e = p / fres                                                    # k_s D at the samples
            lobe = self._prior(c, e, lobe, counts)
            if holds and it == REFIT_COUNT_AT:
                counts = lobe.counts
            tables, ks_y, prior_s = self._tabulate(c, e, lobe)
            tables = np.where(c.ok[:, None], tables, self._default[None])
            if previous is not None:
                changes.append(float(lobe_kernels.relative_change(tables, previous)))
            previous = tables
            chroma = specular_chroma(spec, y, c.valid)
            ks = ks_y[:, None] * chroma
            if self.diffuse == "prior":
                # k_s = 1: the prior's E is k_s D already
                spec_y = ops.specular_brdf(1.0, fres, prior_s, *sigma)
                diffuse = np.where(start.hold[:, None], diffuse,
                                   prior_diffuse(c.rho, c.valid, spec_y, chroma, self.dim_fraction))
            if changes and changes[-1] < self.tol:
                fresh = self._prior(c, e) if holds and counts is not None else None   # both, cold
                if fresh is None or np.array_equal(fresh.counts, counts):
                    break
                counts, lobe = fresh.counts, fresh            # iterate on at the new counts
        return Round(start, tables, diffuse, ks, lobe, sigma, p, e, prior_s, np.array(changes))

    def _store(self, sel, s: TexelSamples, c: ChunkInputs, r: Round):
        """The chunk's result: the last round's estimates, table or lobe (step 8)."""
        n, ok = c.ok.size, c.ok
        fres = fresnel_at_samples(c.cos_d, r.start.eta)
        model, tables, ks, eta, diffuse = (held_out_choice(
            self.grid, s, c, r, fres, lambda: self._tabulate(c, r.e, r.lobe, with_ratio=False)[:2])
            if self.lobe_fallback else (np.full(n, TABLE, np.int8), r.tables, r.ks, r.start.eta, r.diffuse))
        fres = fresnel_at_samples(c.cos_d, eta) if (model == JOINT).any() else fres
        self.tables_[sel] = tables.reshape(n, *self.grid.shape)
        self.parametric_[sel], self.joint_[sel] = model != TABLE, model == JOINT
        self.eta_determined_[sel] = c.joint_candidates
        self.observed_[sel] = (c.region & ok[:, None]).reshape(n, *self.grid.shape)
        self.sampled_[sel] = (c.sampled & ok[:, None]).reshape(n, *self.grid.shape)
        self.ks_[sel] = np.where(ok[:, None], ks, 0.0)
        self.eta_[sel] = np.where(ok, eta, ETA_START)
        self.albedo_[sel] = np.clip(np.pi * diffuse, 0.0, 1.0)
        self.albedo_held_[sel] = r.start.hold & (model != JOINT)
        self.ok_[sel] = ok
        self.lobe_[sel] = r.lobe.beta
        self.lobe_count_[sel] = r.lobe.lobe_counts()
        self.residual_[sel] = np.where(ok, relative_residual(
            c.rho, c.valid, c.cos_i, fres, c.splat.gather(tables), r.sigma, diffuse, ks), np.inf)
        if self.eta_misfit:
            t = np.repeat(np.log(eta_candidates(self.n_eta) - 1.0)[:, None], n, 1)
            misfit = prior_misfits(lambda e: self._prior(c, e, r.lobe, r.start.counts, search=True).residual,
                                   c.cos_d, r.p, t)
            self.eta_misfit_[sel] = misfit.T

    # -- the steps -------------------------------------------------------------------------
    def _normalised(self, tables, n):
        """Tables (n, size) normalised; all-zero or non-finite ones replaced by the default."""
        t = np.nan_to_num(np.asarray(tables, np.float64).reshape(n, self.grid.size))
        t = np.maximum(t, 0.0)
        norm = t @ self.grid.normalisation_weights
        good = norm > 0
        return np.where(good[:, None], t / np.where(good, norm, 1.0)[:, None], self._default[None])

    @cached_property
    def _default(self):
        """Table for texels without enough samples: isotropic GGX, α = 0.3 (documented)."""
        from microfacet.analytic import make_ndf
        return self.grid.tabulate(make_ndf("ggx", 0.3)).ravel()

    def _prior(self, c: ChunkInputs, e, warm=None, counts=None, search=False, texels=slice(None)) -> LobeFit:
        """The shape prior for estimates ``e`` = k_s D at the samples of the chunk's
        ``texels`` (all, or indices; ``warm`` and ``counts`` theirs): fitted lobes
        (warm-started from ``warm``; ``counts`` per texel once chosen) with their misfit
        (:func:`fitter.prior.lobe_misfit`); in :func:`fitter.refit.refit` too."""
        sweeps = self.sweeps if warm is None or search else self.warm_sweeps
        t = texels
        return fit_prior(e, signal_weight(c.valid[:, t], e), c.slopes_t[t], c.cos4_t[t],
                         self.lobes, sweeps, warm, counts)

    @staticmethod
    def _completed(c: ChunkInputs, tables):
        """``tables`` (N, size); in the refit, their unobserved bins from the completed table,
        scaled to the re-fitted observed bins by least squares over the observed region."""
        if c.base is None:
            return tables
        return lobe_kernels.completed_tables(np.ascontiguousarray(tables, np.float64), c.base, c.region)

    def _tabulate(self, c: ChunkInputs, e, lobe: LobeFit, with_ratio: bool = True):
        """Table of k_s D: prior × push-pulled ratio (1 without ``with_ratio``) in the observed
        region, the prior (:func:`fitter.refit.refit`: the completed table) outside; k_s, D (§5.6)."""
        g = self.grid
        prior_s = transposed(lobe.evaluate(c.slopes_t, c.cos4_t))
        if with_ratio:
            filled = splat_and_fill(g, c.splat, c.splat_disk, *lobe_ratio(c.valid, e, prior_s), c.region)
            tables = lobe.times_ratio(*bin_features(g), filled, c.region)
        else:
            tables = np.maximum(lobe.evaluate_shared(*bin_features(g)), 0.0)
        tables = self._completed(c, tables)
        ks_y = tables @ g.normalisation_weights
        tables /= np.maximum(ks_y, 1e-300)[:, None]
        return tables, ks_y, prior_s


def _specular(c: ChunkInputs, diffuse, sig_i, sig_o):
    """ρ_s (Q, N, 3), its luminance Y and P = 4 Y σ(i) σ(o) = k_s F̂ D at the samples
    (docs/method.md §5.3-5.4)."""
    spec, y = specular_part(c.rho, c.valid, diffuse)
    return spec, y, 4.0 * y * sig_i * sig_o

