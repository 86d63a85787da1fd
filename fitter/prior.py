"""The shape prior of the partial fit: sums of sheared anisotropic GGX lobes in slope
space, their per-texel fits and misfits (docs/method.md §5, "The shape prior").

Why a prior (the paper says nothing here; docs/method.md §5.7): with one fixed view,
each half vector is seen with exactly one light, so cos θ_d = o·h is a function of h
and, for a single texel, F̂(o·h; η) D(h) cannot be split without a prior on the shape of
D (nor can a_d be split from the long tails of the lobe). The prior is a sum of
``lobes`` *sheared anisotropic GGX lobes* in slope space, each

    (E(h) cos⁴θ_h)^(−½) = c₀ + c₁ s_x + c₂ s_y + c₃ s_x² + c₄ s_y² + c₅ s_x s_y,

(s = −h_xy / h_z; exactly linear for a GGX lobe, k_s included), fitted per texel by
weighted linear least squares (several lobes: EM-like backfitting). η is the value for
which E = P/F̂ is best explained by the prior (:mod:`fitter.eta_search`); a_d is what
the prior's specular leaves in the dimmest samples (:mod:`fitter.diffuse`); the prior is
the base of the ratio splatting (:mod:`fitter.splat`) and the documented fallback in
unobserved bins (docs/fitting.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import lobe_kernels as kernels
from .splat_kernels import texel_major

#: Samples with E below this fraction of the texel's peak carry no weight in the lobe fit.
SIGNAL_FLOOR = 1e-3
#: The lobe fit weighs relative errors of E by (E / E_max)^this: > 0 makes the bright
#: part of the lobe, where the signal is, determine its shape, and the dim tail (where
#: an error in a_d shows) follow from it.
LOBE_WEIGHT_POWER = 1.0
#: Widest lobe of the prior (GGX α) when it is a single lobe. Broad lobes are common in
#: measured materials (paper, matte cloth: α ≈ 0.6-0.7); a cap below the true width makes
#: the η search absorb the misfit (η pinned at its floor, a false grazing rise).
ALPHA_MAX_SINGLE = 1.0
#: Widest lobe of a mixture: with two lobes a broad one trades off against the other lobe
#: and the diffuse term, so each is held narrower.
ALPHA_MAX = 0.5
#: ``lobes="auto"``: a texel gets the two-lobe prior only where it has less than this
#: fraction of the single lobe's misfit.
LOBE_GAIN = 0.5
#: The lobe of no texel (used for the second lobe of a single-lobe texel).
NO_LOBE = np.array([1e6, 0.0, 0.0, 1e6, 1e6, 0.0])


def slopes(h):
    """The slopes s = −h_xy / max(h_z, 10⁻⁶) (..., 2) of unit vectors ``h`` (..., 3), in
    which the lobe is a quadratic form, and cos⁴θ_h (...). The per-sample kernels make the
    features of :func:`slope_features` from them as they read them."""
    cz = np.maximum(h[..., 2], 1e-6)
    return -h[..., :2] / cz[..., None], cz ** 4


def slope_features(h):
    """Features [1, s_x, s_y, s_x², s_y², s_x s_y] of the slope-space lobe, (..., 6),
    and cos⁴θ_h."""
    s, cos4 = slopes(h)
    sx, sy = s[..., 0], s[..., 1]
    return np.stack([np.ones_like(sx), sx, sy, sx * sx, sy * sy, sx * sy], -1), cos4


@lru_cache(maxsize=4)
def bin_features(grid):
    """:func:`slope_features` of the bin centres of ``grid`` (an NDFGrid), computed once."""
    return slope_features(grid.centre_directions.reshape(-1, 3))


def signal_weight(valid, e):
    """1 for bright samples, falling linearly below 1% of the texel's peak, 0 below
    SIGNAL_FLOOR: dim samples' relative errors are dominated by the diffuse part."""
    emax = np.max(np.where(valid, e, 0.0), axis=0, keepdims=True)
    r = e / np.maximum(emax, 1e-300)
    return np.where(valid & (r > SIGNAL_FLOOR), np.clip(r / 0.01, 0.0, 1.0), 0.0)


@dataclass
class LobeFit:
    """Per-texel sum of K sheared anisotropic GGX lobes,
    E(h) = Σ_k 1 / ((X(h)·β_k)² cos⁴θ_h)."""

    beta: np.ndarray        # (N, K, 6)
    residual: np.ndarray    # (N,) weighted relative misfit at the samples
    counts: np.ndarray | None = None   # (N,) lobes in use per texel (lobes="auto")
    pair: np.ndarray | None = None     # (N, 2, 6) the two-lobe fit, to warm-start the next one

    def lobe_counts(self) -> np.ndarray:
        """Lobes in use per texel (N,): ``counts`` where chosen (lobes="auto"), else K."""
        return self.counts if self.counts is not None else np.full(len(self.beta), self.beta.shape[1])

    def subset(self, sel) -> "LobeFit":
        """The fits of texels ``sel`` (indices)."""
        def take(a):
            return None if a is None else a[sel]
        return LobeFit(self.beta[sel], take(self.residual), take(self.counts), take(self.pair))

    def evaluate(self, slopes_t, cos4_t):
        """E (N, Q) at per-texel directions: slopes (N, Q, 2), cos⁴θ (N, Q), texel-major
        (:func:`slopes`; :func:`fitter.lobe_kernels.lobes_at_samples`)."""
        return kernels.lobes_at_samples(*self._common(slopes_t, cos4_t))

    def evaluate_shared(self, feats, cos4):
        """E of every texel at common directions: features (M, 6), cos⁴θ (M,) → (N, M)."""
        return kernels.lobes_at_directions(*self._common(feats.T, cos4))

    def times_ratio(self, feats, cos4, ratio, region):
        """max(E · r, 0) (N, M) of every texel at common directions (features (M, 6),
        cos⁴θ (M,)): r = ``ratio`` (N, M) where ``region`` (N, M) and ratio > 0, else 1
        (:func:`fitter.lobe_kernels.lobes_times_ratio`)."""
        return kernels.lobes_times_ratio(*self._common(feats.T, cos4), np.ascontiguousarray(ratio, np.float64),
                                         np.ascontiguousarray(region, bool))

    def _common(self, feats, cos4):
        return (np.ascontiguousarray(self.beta, np.float64), np.ascontiguousarray(feats, np.float64),
                np.ascontiguousarray(cos4, np.float64))


# -- one lobe in GGX form ------------------------------------------------------------------
def _positive_lobe(beta, y_min, alpha_max=None):
    """Make each lobe a proper, supported one. In GGX form
    X·β = y₀ (1 + (s − s₀)ᵀ A' (s − s₀)), A' = diag(1/α²) in its axes; ``y_min`` is the
    smallest observed (E cos⁴)^(−½), i.e. the brightest sample. A partial patch may leave
    the quadratic form indefinite or flat in some direction; a lobe wider than
    ``alpha_max`` (default ALPHA_MAX) is not supported by the data, so the eigenvalues of
    y₀A' are raised to y_min / alpha_max². A peak more than twice as bright as anything
    observed is an extrapolation the data do not support either: y₀ ≥ y_min / √2."""
    alpha_max = ALPHA_MAX if alpha_max is None else alpha_max
    lam, vec = np.linalg.eigh(_quadratic_form(beta))
    lam = np.maximum(lam, (y_min / alpha_max ** 2)[:, None])
    a = np.einsum("nij,nj,nkj->nik", vec, lam, vec)
    vertex = _vertex(a, beta)
    y0 = np.maximum(beta[:, 0] - vertex, y_min / np.sqrt(2.0))
    c0 = y0 + vertex
    return np.column_stack([c0, beta[:, 1:3], a[:, 0, 0], a[:, 1, 1], 2.0 * a[:, 0, 1]])


def _quadratic_form(beta):
    """The (N, 2, 2) matrix y₀A' of the slope-quadratic terms of lobes β (N, 6)."""
    return np.stack([np.stack([beta[:, 3], 0.5 * beta[:, 5]], -1),
                     np.stack([0.5 * beta[:, 5], beta[:, 4]], -1)], -2)


def _vertex(a, beta):
    """s₀ᵀ (y₀A') s₀ = c₀ − y₀ of lobes β with quadratic form ``a``, where the centre
    s₀ = −½ a⁻¹ (β₁, β₂) is the minimum of X·β."""
    centre = -0.5 * np.linalg.solve(a, beta[:, 1:3, None])[..., 0]
    return np.einsum("ni,nij,nj->n", centre, a, centre)


def lobe_width(beta) -> np.ndarray:
    """GGX width √(α_u α_v) of lobes β (N, 6) made proper by :func:`_positive_lobe`:
    X·β = y₀ (1 + (s − s₀)ᵀ A' (s − s₀)) with A' = diag(1/α²), so α_u α_v = y₀ / √det(y₀A')."""
    a = _quadratic_form(beta)
    y0 = beta[:, 0] - _vertex(a, beta)
    return np.sqrt(np.maximum(y0, 0.0) / np.sqrt(np.maximum(np.linalg.det(a), 1e-300)))


def lobe_axes(beta):
    """The GGX form of lobes β (N, 6) made proper by :func:`_positive_lobe`: widths
    α_u ≥ α_v and the angle ψ ∈ [0, π) of the α_u axis (N,) each, as
    :class:`fitter.ggx_baseline.AnisotropicGGX` parametrises its lobe. y₀A' = V diag(λ) Vᵀ
    with A' = diag(1/α²) in the lobe's axes, so α_k = √(y₀ / λ_k); slopes are −h_xy/h_z,
    whose sign a quadratic form does not see."""
    a = _quadratic_form(beta)
    y0 = np.maximum(beta[:, 0] - _vertex(a, beta), 1e-300)
    lam, vec = np.linalg.eigh(a)                              # ascending: λ_0 is α_u's
    alpha = np.sqrt(y0[:, None] / np.maximum(lam, 1e-300))
    return alpha[:, 0], alpha[:, 1], np.arctan2(vec[:, 1, 0], vec[:, 0, 0]) % np.pi


def fit_lobe(e, weight, slopes_t, cos4, power: float | None = None,
             alpha_max: float | None = None) -> np.ndarray:
    """One lobe: weighted linear least squares of (E cos⁴)^(−½) on the slope features,
    per texel; ``e``, ``weight``, ``cos4`` (N, Q), ``slopes_t`` (N, Q, 2) → β (N, 6).

    The weight is made relative (× E cos⁴ = 1/y²) times (E/E_max)^power, so the fit
    minimises relative errors of E, the bright part counting most. Samples with E ≤ 0
    are ignored; a texel with none gets a negligible lobe.
    """
    power = LOBE_WEIGHT_POWER if power is None else power
    m, b, wsum, y_min = kernels.lobe_normal_equations(   # Xᵀ W X, Xᵀ W y (compiled)
        *(np.ascontiguousarray(a, np.float64) for a in (e, weight, slopes_t, cos4)), float(power))
    m += 1e-9 * np.trace(m, axis1=1, axis2=2)[:, None, None] * np.eye(6) + 1e-30 * np.eye(6)
    beta = np.linalg.solve(m, b[..., None])[..., 0]
    beta[wsum <= 0] = NO_LOBE
    return _positive_lobe(beta, np.where(np.isfinite(y_min), y_min, 1e6), alpha_max)


# -- misfits -------------------------------------------------------------------------------
def _misfits(e, e_fit, weight):
    """Both misfits of :func:`fitter.lobe_kernels.lobe_misfits` for texel-major (N, Q)
    arrays, with W = weight (E/E_max)^LOBE_WEIGHT_POWER and r = Ê/E − 1 over E > 0."""
    return kernels.lobe_misfits(*(np.ascontiguousarray(a, np.float64) for a in (e, e_fit, weight)),
                                float(LOBE_WEIGHT_POWER))


def lobe_misfit(e, e_fit, weight):
    """Σ W (Ê/E − 1)² / Σ W per texel, W = weight (E/E_max)^LOBE_WEIGHT_POWER over E > 0;
    (N, Q) arrays."""
    return _misfits(e, e_fit, weight)[0]


def noise_misfit(e, e_fit, weight):
    """The part of :func:`lobe_misfit` that sample noise explains, per texel: half the
    weighted mean square difference of the relative residuals of consecutive samples.
    Consecutive samples are neighbouring LEDs of one gantry step, close in h, so a smooth
    misfit of the prior cancels in their difference and noise does not. (Q, N) arrays,
    as the fit holds its samples."""
    return _misfits(*(texel_major(a) for a in (e, e_fit, weight)))[1]


# -- sums of lobes -------------------------------------------------------------------------
def _local_weight(e, slopes_t, weight, radius):
    """``weight`` times a Gaussian window (in slope space) around each texel's brightest
    sample of ``e``: it isolates one lobe for the initial fit. (N, Q) arrays."""
    k = np.argmax(np.where(weight > 0, e, -np.inf), axis=1)
    centre = slopes_t[np.arange(e.shape[0]), k]                       # (N, 2)
    d2 = np.sum((slopes_t - centre[:, None]) ** 2, -1)
    return weight * np.exp(-0.5 * d2 / radius ** 2)


def fit_lobes(e, weight, slopes_t, cos4, lobes: int = 1, sweeps: int = 6,
              radius: float = 0.15, init=None) -> LobeFit:
    """A sum of ``lobes`` lobes for estimates ``e`` with ``weight`` and ``cos4`` (N, Q),
    slopes (N, Q, 2). Lobe k starts as a fit inside a window of ``radius``
    (slopes) around the brightest sample of what lobes < k leave; then ``sweeps``
    EM-like rounds refit each lobe to its share E · E_k / Σ_j E_j of the data (shares
    stay positive, unlike plain residuals). ``init`` (N, lobes, 6) warm-starts the
    rounds instead."""
    def one(beta):
        return LobeFit(beta[:, None], None).evaluate(slopes_t, cos4)

    if lobes == 1:
        beta = fit_lobe(e, weight, slopes_t, cos4, alpha_max=ALPHA_MAX_SINGLE)
        return LobeFit(beta[:, None], lobe_misfit(e, one(beta), weight))
    betas, parts = [], []
    if init is not None:
        betas = [init[:, k] for k in range(lobes)]
        parts = [one(b) for b in betas]
    for _ in range(lobes if init is None else 0):
        rest = e - sum(parts) if parts else e
        # The window only constrains the lobe near its peak: cap its width at 2 radii.
        betas.append(fit_lobe(rest, _local_weight(rest, slopes_t, weight, radius), slopes_t, cos4,
                              alpha_max=2.0 * radius))
        parts.append(one(betas[-1]))
    for _ in range(sweeps):
        total = np.maximum(sum(parts), 1e-300)
        shares = [e * pk / total for pk in parts]
        for k in range(lobes):
            betas[k] = fit_lobe(shares[k], weight, slopes_t, cos4)
            parts[k] = one(betas[k])
    return LobeFit(np.stack(betas, 1), lobe_misfit(e, sum(parts), weight))


def fit_lobes_auto(e, weight, slopes_t, cos4, counts=None, sweeps: int = 6,
                   init=None) -> LobeFit:
    """One or two lobes per texel. With ``counts`` None both priors are fitted and a
    texel gets two where their misfit is below LOBE_GAIN × the single lobe's (a second
    lobe always fits a little better; it must earn its parameters). With ``counts`` (N,)
    given, each texel's prior is refitted with that many lobes. ``init`` (N, 2, 6)
    warm-starts the two-lobe fits. Single-lobe texels carry NO_LOBE as their second.
    (N, Q) arrays, as :func:`fit_lobes`."""
    n = e.shape[0]

    def part(sel, k):
        sub = fit_lobes(e[sel], weight[sel], slopes_t[sel], cos4[sel], k,
                        sweeps=sweeps, init=None if init is None or k == 1 else init[sel])
        return sub.beta, sub.residual

    if counts is None:
        b1, r1 = part(slice(None), 1)
        b2, r2 = part(slice(None), 2)
        two = r2 < LOBE_GAIN * r1
        pair = b2
    else:
        two = counts == 2
        fits = {1: (np.zeros((n, 1, 6)), np.zeros(n)), 2: (np.zeros((n, 2, 6)), np.zeros(n))}
        for k, sel in ((1, ~two), (2, two)):
            if sel.any():
                # all texels alike: the whole chunk, so no copies of its (N, Q, 2)
                # slopes in each of the round's many prior fits
                sel = slice(None) if sel.all() else sel
                fits[k][0][sel], fits[k][1][sel] = part(sel, k)
        (b1, r1), (b2, r2) = fits[1], fits[2]
        pair = None
    beta = np.where(two[:, None, None], b2,
                    np.concatenate([b1, np.broadcast_to(NO_LOBE, (n, 1, 6))], 1))
    return LobeFit(beta, np.where(two, r2, r1), counts=np.where(two, 2, 1), pair=pair)


def fit_prior(e, weight, slopes_t, cos4, lobes, sweeps: int, warm: LobeFit | None = None,
              counts=None) -> LobeFit:
    """The prior of ``lobes`` lobes (an int, or "auto": :func:`fit_lobes_auto`, with the
    per-texel ``counts`` once chosen) for estimates ``e`` and ``weight`` (Q, N, as the
    fit holds its samples; fitted texel-major), slopes (N, Q, 2) and cos⁴θ (N, Q),
    warm-started from the fit ``warm`` (its two-lobe fit, for "auto")."""
    e, weight = texel_major(e), texel_major(weight)
    if lobes == "auto":
        init = None if warm is None else (warm.pair if warm.pair is not None else warm.beta)
        return fit_lobes_auto(e, weight, slopes_t, cos4, counts, sweeps, init)
    return fit_lobes(e, weight, slopes_t, cos4, lobes, sweeps=sweeps,
                     init=None if warm is None else warm.beta)
