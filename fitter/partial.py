"""Per-texel partial NDFs, k_s, η and albedo from BRDF samples (docs/method.md §5).

:class:`PartialNDFFit` follows docs/method.md §5 step by step, vectorised over a chunk of
texels (matrix products and ``bincount`` scatters, no Python loop per texel):

1. BRDF samples ρ_q come from :mod:`fitter.samples`.
2. Diffuse: a_d/π = a low percentile of ρ_q per channel on the first pass (for
   single-lobe texels the albedo of an anisotropic GGX fit, see _initial_diffuse); afterwards
   the median of ρ_q − (predicted specular), which is unbiased under symmetric noise and
   exact without noise (GGX-like lobes have long tails, so min_q ρ_q is biased high).
   Single-lobe texels with a broad prior (wider than BROAD_LOBE) keep the GGX albedo:
   there a_d and the lobe are not separable by the dim samples (_hold_broad).
3. Specular: ρ_s = ρ − a_d/π, reduced to luminance Y (Rec. 709 weights) for the NDF;
   its RGB ratio gives the colour of k_s.
4. Half vectors h_q; each sample estimates P(h_q) = k_s F̂ D(h_q) = 4 Y_q σ(i_q) σ(o)
   (σ = 1 on the first pass). Dividing by F̂(i_q·h_q; η) leaves E_q = k_s D(h_q).
   Splatting: the *ratio* of E_q to a smooth base lobe (below) is splatted bilinearly
   into the grid; the table is base × ratio. A ratio varies far less across a bin than
   a peaked D, so the bin-centre values are not smeared by the offsets of the samples
   from the centres. Bins that hold little sample weight (the rig's half vectors leave
   gaps between LED tracks, widest near the pole where bins are tiny) take the ratio
   splatted on a raster over the projected disk (h_x, h_y) and filled there by push-pull
   (Gortler et al. 1996), where neighbouring cells are close in angle everywhere.
   The observed region is the set of bins whose half vector lies in the closure (one
   cell) of the cells of a 2D raster over the projected hemisphere (h_x, h_y) that hold
   samples; filled values are used inside it only. A raster in (h_x, h_y) rather than
   in (ring, azimuth) indices keeps the near-pole bins, which are tiny, together.
5. Iterate: σ(i_q), σ(o) from the current D (the coarse σ table of
   :mod:`microfacet.tables`, looked up bilinearly, exactly as :class:`microfacet.brdf.BRDF`
   renders), re-estimate, until the table changes by less than ``tol``.
6. k_s = ∫ P(h) (h·n) dω over the completed table; D = P / k_s.
7. η: a grid search over η ∈ ops.ETA_FIT_RANGE = [1.2, 20] (log-spaced in η − 1) for
   the largest η within ETA_TOLERANCE of the best misfit above the noise floor
   (:func:`conservative_eta`, :func:`noise_misfit`).

Identifiability of η and the fallback (docs/method.md §5 says nothing here): with one fixed
view, each half vector is seen with exactly one light, so cos θ_d = o·h is a function of
h and, for a single texel, F̂(o·h; η) D(h) cannot be split without a prior on the shape
of D (nor can a_d be split from the long tails of the lobe). The prior is a sum of
``n_lobes`` *sheared anisotropic GGX lobes* in slope space, each

    (E(h) cos⁴θ_h)^(−½) = c₀ + c₁ s_x + c₂ s_y + c₃ s_x² + c₄ s_y² + c₅ s_x s_y,

(s = −h_xy / h_z; exactly linear for a GGX lobe, k_s included), fitted per texel by
weighted linear least squares (several lobes: EM-like backfitting). η is the value for
which E = P/F̂ is best explained by the prior; a_d is what the prior's specular leaves
in the dimmest samples; the prior is the base of the ratio splatting and the documented
fallback in unobserved bins (docs/fitting.md). :func:`refit`, after synthesis
(§6) has completed the NDFs, takes σ and the unobserved bins from the completed tables.

Known limit: when one lobe of a two-lobe NDF lies mostly outside the observed patch
(e.g. satin2 turned by ~120° for the default test rig), the per-texel fit can settle in
a wrong (η, lobe) basin; such texels need synthesis and :func:`refit`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from microfacet import ops
from microfacet.ops import LUMINANCE
from microfacet.grid import DEFAULT_GRID, NDFGrid
from microfacet.tables import SIGMA_GRID

from .samples import TexelSamples

#: The η search range (F̂ is almost flat beyond 20; see ops.ETA_FIT_RANGE for the floor).
ETA_LOW, ETA_HIGH = ops.ETA_FIT_RANGE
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
#: A single-lobe prior wider than this (GGX √(α_u α_v)) keeps the diffuse albedo of the
#: GGX fit (:meth:`PartialNDFFit._hold_broad`): the synthetic α = 0.7 GGX is where the
#: fixed point of a_d was seen to fail. For scale: the prior of paper_white is ≈ 0.6,
#: a single lobe fitted over the two lobes of the demo satin ≤ 0.4, vinyl ≈ 0.1.
BROAD_LOBE = 0.5
#: ... and only where that lobe explains the data: :func:`lobe_misfit` below this
#: (a relative RMS misfit of ≈ 20 %). Paper's is ≈ 0.003; a single lobe stretched over
#: the two lobes of a satin texel ≈ 0.5.
BROAD_LOBE_MISFIT = 0.05
#: ``n_lobes="auto"``: a texel gets the two-lobe prior only where it has less than this
#: fraction of the single lobe's misfit.
LOBE_GAIN = 0.5
#: The lobe of no texel (used for the second lobe of a single-lobe texel).
NO_LOBE = np.array([1e6, 0.0, 0.0, 1e6, 1e6, 0.0])
#: Cells per side of the raster over the projected disk on which holes in the observed
#: region are filled (:meth:`PartialNDFFit._fill_holes`); a cell is 1/32 of the disk's
#: radius (≈ 1.8° near the pole), about the spacing of the rig's half vectors.
FILL_RASTER = 64
#: Summed splat weight at which a bin (or raster cell) counts as sampled; below it, its
#: value blends towards the filled one.
FULL_WEIGHT = 0.25
#: η held during the first ``eta_warmup`` passes (a common dielectric).
ETA_START = 1.5
#: η search: the largest η whose misfit exceeds the smallest by at most this fraction
#: of the smallest's excess over the noise floor (:func:`conservative_eta`). With one
#: view, η is identified only through the prior's shape (module docstring), so where
#: the prior does not fit exactly the misfit is flat over a wide range of η; the largest
#: such η is the weakest grazing rise the data allow. A false rise grows without bound
#: towards grazing angles (F̂ → 1 / F(1; η)), a missing one is bounded. Where the prior
#: fits (a microfacet material), the minimum is sharp and this is the best-fitting η.
ETA_TOLERANCE = 0.1


# -- geometry ------------------------------------------------------------------------------
def half_vectors(wi, wo):
    """h = normalize(i + o) (docs/method.md §1) and cos θ_d = i·h, for wi (Q, N, 3), wo (N, 3)."""
    h = wi + wo[None]
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    return h, np.sum(wi * h, axis=-1)


def slope_features(h):
    """Features [1, s_x, s_y, s_x², s_y², s_x s_y] of the slope-space lobe, (..., 6),
    and cos⁴θ_h."""
    cz = np.maximum(h[..., 2], 1e-6)
    sx, sy = -h[..., 0] / cz, -h[..., 1] / cz
    return np.stack([np.ones_like(sx), sx, sy, sx * sx, sy * sy, sx * sy], -1), cz ** 4


# -- σ (docs/method.md §2), as the renderer computes it ---------------------------------------
@lru_cache(maxsize=4)
def _sigma_matrix(grid: NDFGrid, sigma_grid: NDFGrid) -> np.ndarray:
    """(sigma_grid.size, grid.size) float32 S with S @ D = σ at the σ-table directions."""
    dirs = sigma_grid.centre_directions.reshape(-1, 3)
    return np.concatenate([grid.projected_area_matrix(dirs[a:a + 256])
                           for a in range(0, len(dirs), 256)]).astype(np.float32)


class SigmaLookup:
    """σ(i_q) and σ(o) of a chunk of texels for any tables D, by matrix products.

    Only the σ-table cells that the chunk's directions touch are computed: σ_cells =
    D @ S_usedᵀ (one GEMM), then the bilinear stencil of :func:`microfacet.brdf.lookup`.
    """

    def __init__(self, grid: NDFGrid, wi, wo, sigma_grid: NDFGrid = SIGMA_GRID):
        k = np.concatenate([wi, wo[None]], axis=0)                    # (Q+1, N, 3)
        idx, self.w = ops.bilinear_stencil(ops.NP, *sigma_grid.continuous_coords(k),
                                           sigma_grid.n_theta, sigma_grid.n_phi)
        idx = np.stack(idx)                                           # (4, Q+1, N)
        used, inv = np.unique(idx, return_inverse=True)
        self.idx = inv.reshape(idx.shape)
        self.S = _sigma_matrix(grid, sigma_grid)[used]                # (U, size)

    def __call__(self, tables):
        """σ(i) (Q, N) and σ(o) (N,) for flat tables (N, size)."""
        cells = tables.astype(np.float32) @ self.S.T                  # (N, U)
        n = np.arange(cells.shape[0])[None, :]
        s = sum(wk * cells[n, ik] for ik, wk in zip(self.idx, self.w)).astype(np.float64)
        return s[:-1], s[-1]


# -- the base lobes (the shape prior; see the module docstring) --------------------------
@dataclass
class LobeFit:
    """Per-texel sum of K sheared anisotropic GGX lobes,
    E(h) = Σ_k 1 / ((X(h)·β_k)² cos⁴θ_h)."""

    beta: np.ndarray        # (N, K, 6)
    residual: np.ndarray    # (N,) weighted relative misfit at the samples
    counts: np.ndarray | None = None   # (N,) lobes in use per texel (n_lobes="auto")
    pair: np.ndarray | None = None     # (N, 2, 6) the two-lobe fit, to warm-start the next one

    def evaluate(self, feats, cos4):
        """E at per-texel directions: features (..., N, 6), cos⁴θ (..., N) → (..., N)."""
        y = np.matmul(feats[..., None, :], self.beta.transpose(0, 2, 1))[..., 0, :]
        return np.sum(1.0 / np.maximum(y, 1e-9) ** 2, -1) / cos4

    def evaluate_shared(self, feats, cos4):
        """E of every texel at common directions: features (M, 6), cos⁴θ (M,) → (N, M)."""
        n, l = self.beta.shape[:2]
        y = (self.beta.reshape(n * l, 6) @ feats.T).reshape(n, l, -1)
        return np.sum(1.0 / np.maximum(y, 1e-9) ** 2, 1) / cos4[None]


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


def fit_lobe(e, weight, feats_t, cos4, power: float | None = None,
             alpha_max: float | None = None) -> np.ndarray:
    """One lobe: weighted linear least squares of (E cos⁴)^(−½) on the slope features,
    per texel; ``e``, ``weight``, ``cos4`` (Q, N), ``feats_t`` (N, Q, 6) → β (N, 6).

    The weight is made relative (× E cos⁴ = 1/y²) times (E/E_max)^power, so the fit
    minimises relative errors of E, the bright part counting most. Samples with E ≤ 0
    are ignored; a texel with none gets a negligible lobe.
    """
    power = LOBE_WEIGHT_POWER if power is None else power
    pos = e > 0
    y = np.where(pos, 1.0 / np.sqrt(np.where(pos, e * cos4, 1.0)), 0.0)
    emax = np.max(np.where(pos, e, 0.0), axis=0, keepdims=True)
    w = np.where(pos, weight * e * cos4 * (e / np.maximum(emax, 1e-300)) ** power, 0.0).T
    xw = feats_t * w[..., None]
    xwt = xw.transpose(0, 2, 1)
    m = np.matmul(xwt, feats_t)                                          # (N, 6, 6)
    b = np.matmul(xwt, y.T[..., None])[..., 0]
    m += 1e-9 * np.trace(m, axis1=1, axis2=2)[:, None, None] * np.eye(6) + 1e-30 * np.eye(6)
    beta = np.linalg.solve(m, b[..., None])[..., 0]
    empty = w.sum(1) <= 0
    beta[empty] = [1e6, 0, 0, 1e6, 1e6, 0]
    y_min = np.min(np.where(w.T > 0, y, np.inf), axis=0)
    return _positive_lobe(beta, np.where(np.isfinite(y_min), y_min, 1e6), alpha_max)


def _relative_residuals(e, e_fit, weight):
    """W = weight (E/E_max)^LOBE_WEIGHT_POWER and r = Ê/E − 1 over E > 0 (0 elsewhere)."""
    pos = e > 0
    emax = np.max(np.where(pos, e, 0.0), axis=0, keepdims=True)
    w = np.where(pos, weight * (np.maximum(e, 0) / np.maximum(emax, 1e-300)) ** LOBE_WEIGHT_POWER, 0.0)
    r = np.where(pos, e_fit / np.where(pos, e, 1.0) - 1.0, 0.0)
    return w, r


def lobe_misfit(e, e_fit, weight):
    """Σ W (Ê/E − 1)² / Σ W with W = weight (E/E_max)^LOBE_WEIGHT_POWER over E > 0."""
    w, r = _relative_residuals(e, e_fit, weight)
    return np.sum(w * r * r, 0) / np.maximum(np.sum(w, 0), 1e-300)


def noise_misfit(e, e_fit, weight):
    """The part of :func:`lobe_misfit` that sample noise explains, per texel: half the
    weighted mean square difference of the relative residuals of consecutive samples.
    Consecutive samples are neighbouring LEDs of one gantry step, close in h, so a smooth
    misfit of the prior cancels in their difference and noise does not."""
    w, r = _relative_residuals(e, e_fit, weight)
    wp = np.sqrt(w[1:] * w[:-1])
    return 0.5 * np.sum(wp * (r[1:] - r[:-1]) ** 2, 0) / np.maximum(np.sum(wp, 0), 1e-300)


def _local_weight(e, feats_q, weight, radius):
    """``weight`` times a Gaussian window (in slope space) around each texel's brightest
    sample of ``e``: it isolates one lobe for the initial fit."""
    k = np.argmax(np.where(weight > 0, e, -np.inf), axis=0)
    centre = feats_q[k, np.arange(e.shape[1]), 1:3]                   # (N, 2)
    d2 = np.sum((feats_q[..., 1:3] - centre[None]) ** 2, -1)
    return weight * np.exp(-0.5 * d2 / radius ** 2)


def fit_lobes(e, weight, feats_t, feats_q, cos4, n_lobes: int = 1, sweeps: int = 6,
              radius: float = 0.15, init=None) -> LobeFit:
    """A sum of ``n_lobes`` lobes. Lobe k starts as a fit inside a window of ``radius``
    (slopes) around the brightest sample of what lobes < k leave; then ``sweeps``
    EM-like rounds refit each lobe to its share E · E_k / Σ_j E_j of the data (shares
    stay positive, unlike plain residuals). ``init`` (N, n_lobes, 6) warm-starts the
    rounds instead."""
    def one(beta):
        return LobeFit(beta[:, None], None).evaluate(feats_q, cos4)

    if n_lobes == 1:
        beta = fit_lobe(e, weight, feats_t, cos4, alpha_max=ALPHA_MAX_SINGLE)
        return LobeFit(beta[:, None], lobe_misfit(e, one(beta), weight))
    betas, parts = [], []
    if init is not None:
        betas = [init[:, k] for k in range(n_lobes)]
        parts = [one(b) for b in betas]
    for _ in range(n_lobes if init is None else 0):
        rest = e - sum(parts) if parts else e
        # The window only constrains the lobe near its peak: cap its width at 2 radii.
        betas.append(fit_lobe(rest, _local_weight(rest, feats_q, weight, radius), feats_t, cos4,
                              alpha_max=2.0 * radius))
        parts.append(one(betas[-1]))
    for _ in range(sweeps):
        total = np.maximum(sum(parts), 1e-300)
        shares = [e * pk / total for pk in parts]
        for k in range(n_lobes):
            betas[k] = fit_lobe(shares[k], weight, feats_t, cos4)
            parts[k] = one(betas[k])
    return LobeFit(np.stack(betas, 1), lobe_misfit(e, sum(parts), weight))


def fit_lobes_auto(e, weight, feats_t, feats_q, cos4, counts=None, sweeps: int = 6,
                   init=None) -> LobeFit:
    """One or two lobes per texel. With ``counts`` None both priors are fitted and a
    texel gets two where their misfit is below LOBE_GAIN × the single lobe's (a second
    lobe always fits a little better; it must earn its parameters). With ``counts`` (N,)
    given, each texel's prior is refitted with that many lobes. ``init`` (N, 2, 6)
    warm-starts the two-lobe fits. Single-lobe texels carry NO_LOBE as their second."""
    n = e.shape[1]

    def part(sel, k):
        sub = fit_lobes(e[:, sel], weight[:, sel], feats_t[sel], feats_q[:, sel], cos4[:, sel], k,
                        sweeps=sweeps, init=None if init is None or k == 1 else init[sel])
        return sub.beta, sub.residual

    if counts is None:
        b1, r1 = part(slice(None), 1)
        b2, r2 = part(slice(None), 2)
        two = r2 < LOBE_GAIN * r1
        pair = b2
    else:
        two = counts == 2
        b1, r1 = np.zeros((n, 1, 6)), np.zeros(n)
        b2, r2 = np.zeros((n, 2, 6)), np.zeros(n)
        if np.any(~two):
            b1[~two], r1[~two] = part(~two, 1)
        if np.any(two):
            b2[two], r2[two] = part(two, 2)
        pair = None
    beta = np.where(two[:, None, None], b2,
                    np.concatenate([b1, np.broadcast_to(NO_LOBE, (n, 1, 6))], 1))
    return LobeFit(beta, np.where(two, r2, r1), counts=np.where(two, 2, 1), pair=pair)


# -- push-pull (Gortler et al. 1996) -------------------------------------------------------
def push_pull(values, weights):
    """Fill (N, a, b) ``values`` where ``weights`` (in [0, 1]) are low, from a pyramid of
    weighted averages (Gortler et al. 1996: 2 × 2 blocks down, bilinear up, edges
    clamped); bins with weight 1 keep their values. Computed in float32."""
    w = np.clip(weights, 0.0, 1.0).astype(np.float32)
    v = np.where(w > 0, values, 0.0).astype(np.float32)
    return _push_pull(v * w, w)


def _push_pull(vw, w):
    """Push-pull on premultiplied values ``vw`` = v·w; returns the filled v."""
    n, na, nb = w.shape
    v = np.where(w > 0, vw / np.maximum(w, 1e-30), 0.0)
    if na <= 1 or nb <= 1:
        return v
    if na % 2 or nb % 2:
        vw = np.pad(vw, ((0, 0), (0, na % 2), (0, nb % 2)))
        w = np.pad(w, ((0, 0), (0, na % 2), (0, nb % 2)))
    ws, vs = _sum2x2(w), _sum2x2(vw)
    clamp = np.minimum(ws, 1.0)
    coarse = _push_pull(vs * (clamp / np.maximum(ws, 1e-30)), clamp)
    # bilinear, not block-constant, so that holes get no steps at block edges
    up = _upsample2(_upsample2(coarse, 1), 2)[:, :na, :nb]
    wf = w[:, :na, :nb]
    return wf * v + (1.0 - wf) * up


def _sum2x2(a):
    """Sums of 2 × 2 blocks of (N, 2a, 2b) → (N, a, b)."""
    return a[:, 0::2, 0::2] + a[:, 1::2, 0::2] + a[:, 0::2, 1::2] + a[:, 1::2, 1::2]


def _upsample2(a, axis: int):
    """Twice as many cells along ``axis``, linear between cell centres, edges clamped."""
    a = np.moveaxis(a, axis, -1)
    p = np.concatenate([a[..., :1], a, a[..., -1:]], -1)
    out = np.empty(a.shape[:-1] + (2 * a.shape[-1],), a.dtype)
    out[..., 0::2] = 0.75 * a + 0.25 * p[..., :-2]
    out[..., 1::2] = 0.75 * a + 0.25 * p[..., 2:]
    return np.moveaxis(out, -1, axis)


def disk_stencil(h, raster: int):
    """Bilinear stencil of unit vectors (..., 3) on a raster × raster grid of cell centres
    over the projected disk (h_x, h_y) ∈ [−1, 1]²: 4 flat cell indices, 4 weights."""
    x = np.clip((h[..., :2] + 1.0) * (0.5 * raster) - 0.5, 0.0, raster - 1.0)
    i0 = np.minimum(np.floor(x).astype(np.int64), raster - 2)
    f = x - i0
    (cx, cy), (fx, fy) = np.moveaxis(i0, -1, 0), np.moveaxis(f, -1, 0)
    idx = (cy * raster + cx, cy * raster + cx + 1, (cy + 1) * raster + cx, (cy + 1) * raster + cx + 1)
    w = ((1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx)
    return idx, w


@lru_cache(maxsize=4)
def _bin_disk_lookup(grid: NDFGrid, raster: int) -> sp.csr_matrix:
    """Bilinear lookup of the grid's bin centres on the disk raster, as a sparse
    (raster², bins) matrix: ``cells @ M`` interpolates every texel's raster at once."""
    idx, w = disk_stencil(grid.centre_directions.reshape(-1, 3), raster)
    bins = np.tile(np.arange(grid.size), 4)
    return sp.csr_matrix((np.concatenate(w), (np.concatenate(idx), bins)), shape=(raster * raster, grid.size))


class Splat:
    """Weighted bilinear splatting of per-sample values (Q, N) of N texels into N grids of
    ``size`` cells, for a fixed stencil (4 × (Q, N) flat cell indices and weights): the
    indices are offset per texel once, so each call is one ``bincount`` per sum."""

    def __init__(self, stencil, size: int):
        idx, w = stencil
        q, n = idx[0].shape
        self.n, self.size = n, size
        self.flat = np.concatenate([(np.arange(n)[None, :] * size + ik).ravel() for ik in idx])
        self.w = np.concatenate([np.broadcast_to(wk, (q, n)).ravel() for wk in w]).astype(np.float32)

    def __call__(self, values, weights):
        """Weighted means (0 where no weight) and summed weights, both (N, size)."""
        wv = self.w * np.tile(np.ravel(weights), 4)
        den = self._sum(wv)
        num = self._sum(wv * np.tile(np.ravel(values), 4))
        return np.where(den > 0, num / np.maximum(den, 1e-300), 0.0), den

    def weights(self, weights):
        """The summed weights alone (N, size), as :meth:`__call__` returns them."""
        return self._sum(self.w * np.tile(np.ravel(weights), 4))

    def _sum(self, stencil_values):
        return np.bincount(self.flat, stencil_values, self.n * self.size).reshape(self.n, self.size)


def fill_on_disk(grid: NDFGrid, splat: Splat, values, weights, raster: int = FILL_RASTER):
    """Per-sample ``values`` (Q, N) splatted (``splat``, made with :func:`disk_stencil` at
    ``raster``) on a raster over the projected disk (h_x, h_y), filled by push-pull and
    looked up bilinearly at the centres of the grid's bins: (N, grid.size). There,
    neighbouring cells are close in angle everywhere; in (ring, φ) index space the
    pyramid's blocks near the pole span tens of degrees of θ and would leak the values
    of one lobe into the gaps of another."""
    cells, cw = splat(values, weights)
    n = cells.shape[0]
    filled = push_pull(cells.reshape(n, raster, raster),
                       np.minimum(cw / FULL_WEIGHT, 1.0).reshape(n, raster, raster)).reshape(n, -1)
    return np.asarray(filled @ _bin_disk_lookup(grid, raster))


# -- the observed region -------------------------------------------------------------------
def _disk_cells(h, raster: int):
    """Cell index of unit vectors (..., 3) in a raster × raster grid over (h_x, h_y)."""
    ij = np.clip(np.floor((h[..., :2] + 1.0) * (0.5 * raster)).astype(np.int64), 0, raster - 1)
    return ij[..., 1] * raster + ij[..., 0]


def _dilate(mask, r):
    out = mask.copy()
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if di or dj:
                out |= _shift(mask, di, dj)
    return out


def _shift(mask, di, dj):
    """Shift (N, G, G) booleans by (di, dj) cells, filling with False."""
    out = np.zeros_like(mask)
    g = mask.shape[1]
    si, di_ = slice(max(di, 0), g + min(di, 0)), slice(max(-di, 0), g + min(-di, 0))
    sj, dj_ = slice(max(dj, 0), g + min(dj, 0)), slice(max(-dj, 0), g + min(-dj, 0))
    out[:, si, sj] = mask[:, di_, dj_]
    return out


def observed_region(grid: NDFGrid, h, use, raster: int = 32, close: int = 1):
    """(N, grid.size) bool: bins inside the region covered by the samples ``use`` (Q, N)
    at half vectors ``h`` (Q, N, 3): the morphological closing (radius ``close`` cells)
    of the occupied cells of a raster over (h_x, h_y)."""
    q, n = use.shape
    cells = _disk_cells(h, raster)
    flat = (np.arange(n)[None, :] * raster * raster + cells)[use]
    occ = np.bincount(flat, minlength=n * raster * raster).reshape(n, raster, raster) > 0
    closed = ~_dilate(~_dilate(occ, close), close) if close else occ
    bin_cells = _disk_cells(grid.centre_directions.reshape(-1, 3), raster)
    return closed.reshape(n, -1)[:, bin_cells]


def masked_quantile(a, mask, q):
    """Per-column quantile ``q`` of ``a`` (Q, N) over the rows where ``mask``; NaN for a
    column with none (vectorised; numpy's nanquantile loops over columns)."""
    srt = np.sort(np.where(mask, a, np.inf), axis=0)
    cnt = mask.sum(0)
    pos = q * np.maximum(cnt - 1, 0)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, np.maximum(cnt - 1, 0))
    cols = np.arange(a.shape[1])
    v_lo, v_hi = srt[lo, cols], srt[hi, cols]
    with np.errstate(invalid="ignore"):
        out = v_lo + (pos - lo) * np.where(np.isfinite(v_hi), v_hi - v_lo, 0.0)
    return np.where(cnt > 0, out, np.nan)


# -- the fit ----------------------------------------------------------------------------
def conservative_eta(t, res, tol: float, floor=0.0, refine: bool = True) -> np.ndarray:
    """Per texel, the largest t (rows ascending, (K, N)) up to which the misfit ``res``
    (K, N) stays within ``tol`` × (its smallest − ``floor``) of its smallest, going up
    from the minimum. ``floor`` (N,) is the part of the misfit that noise explains: under
    noise the tolerance shrinks to the best fit, so noise does not move η. With
    ``refine``: the crossing of the tolerance level between that row and the next, by
    linear interpolation; with no tolerance left, a parabola through the minimum."""
    cols = np.arange(t.shape[1])
    rows = np.arange(len(t))[:, None]
    kmin = np.argmin(res, 0)
    best = res[kmin, cols]
    level = best + tol * np.maximum(best - floor, 0.0)
    above = (res > level) & (rows > kmin)
    k = np.where(above.any(0), np.argmax(above, 0), len(t)) - 1
    if not refine:
        return t[k, cols]
    dt = t[1] - t[0]
    kp = np.clip(kmin, 1, len(t) - 2)
    r0, r1, r2 = (res[kp + d, cols] for d in (-1, 0, 1))
    denom = r0 - 2 * r1 + r2
    frac = np.where(denom > 0, 0.5 * (r0 - r2) / np.where(denom > 0, denom, 1.0), 0.0)
    at_min = t[kp, cols] + np.clip(frac, -1.0, 1.0) * dt
    kn = np.minimum(k + 1, len(t) - 1)
    rk, rn = res[k, cols], res[kn, cols]
    cross = np.where(rn > rk, np.clip((level - rk) / np.where(rn > rk, rn - rk, 1.0), 0.0, 1.0), 0.0)
    beyond = t[k, cols] + np.where(kn > k, cross, 0.0) * dt
    return np.where(level > best, beyond, at_min)


def eta_candidates(n: int = 16) -> np.ndarray:
    """η values of the grid search: log-spaced in η − 1 over [ETA_LOW − 1, ETA_HIGH − 1]."""
    return 1.0 + np.geomspace(ETA_LOW - 1.0, ETA_HIGH - 1.0, n)


@dataclass
class _Chunk:
    """Per-chunk precomputed quantities (everything that does not change per iteration)."""

    rho: np.ndarray         # (Q, N, 3)
    valid: np.ndarray       # (Q, N)
    h: np.ndarray           # (Q, N, 3)
    cos_d: np.ndarray       # (Q, N)
    feats_t: np.ndarray     # (N, Q, 6)
    feats_q: np.ndarray     # (Q, N, 6)
    cos4: np.ndarray        # (Q, N)
    splat: Splat            # bilinear, into the NDF grid
    sigma: SigmaLookup
    region: np.ndarray      # (N, size) bool
    sampled: np.ndarray     # (N, size) bool
    splat_disk: Splat       # into the FILL_RASTER raster over the projected disk
    ggx_diffuse: np.ndarray  # (N, 3) a_d/π of the GGX fit (NaN where not fitted)
    counts: np.ndarray | None = None   # (N,) lobes per texel, once chosen (n_lobes="auto")


class PartialNDFFit:
    """Fit partial per-texel NDFs, k_s, η and albedo to samples (docs/method.md §5).

    Parameters: ``grid`` the NDF layout; ``n_iter``/``tol`` the σ/D fixed-point
    iteration (stop when the mean relative L2 change of the tables falls below ``tol``);
    ``diffuse_percentile`` for the first diffuse estimate; ``n_eta`` η candidates;
    ``chunk`` texels processed at once; ``raster``/``close`` define the observed region;
    ``init`` the starting guess for σ: None (σ = 1 on the first pass, docs/method.md §5.4) or
    tables (nt, nphi) / (N, nt, nphi) from which σ is computed; ``eta`` fixes η (one value,
    or one per texel) instead of fitting it; ``n_lobes`` lobes in the shape prior (1 for single-lobe materials, 2 for
    satin-like ones, or "auto": 1 or 2 per texel, chosen by misfit at the end of round 0
    and then held), ``sweeps``/``warm_sweeps`` their EM rounds (cold / warm-started);
    ``eta_rounds`` η searches, each followed by the fixed-point iteration at that η;
    ``eta_tolerance`` the misfit tolerance of the η choice (ETA_TOLERANCE; 0 = best fit);
    ``diffuse``: "prior" (a_d from the prior's residual, docs/method.md §5.2 made exact) or
    "percentile" (the paper's low percentile only; biased high by the lobe's tails);
    ``dim_fraction`` of the samples used for a_d; ``diffuse_start`` "ggx" or
    "percentile", the first a_d of single-lobe texels (:meth:`_initial_diffuse`; with
    "auto" lobes, set when the count is chosen); ``min_samples`` per texel.

    Attributes after :meth:`fit`: ``tables_`` (N, nt, nphi) normalised D, with the
    fallback lobe in unobserved bins; ``observed_`` (N, nt, nphi) bool; ``sampled_``
    bins that hold samples; ``ks_`` (N, 3); ``eta_`` (N,); ``albedo_`` (N, 3);
    ``lobe_`` (N, K, 6) fallback lobe coefficients (of k_s D; K = 2 for "auto"),
    ``lobe_count_`` (N,) lobes each texel uses; ``ok_`` (N,) texels with
    enough samples; ``history_`` mean relative change of the tables per iteration
    (all rounds in sequence); ``phase_histories_`` the same per chunk and per round
    (round 0 at η = ETA_START, then after each η search); ``n_iter_`` iterations run
    (max over chunks).
    """

    def __init__(self, grid: NDFGrid = DEFAULT_GRID, n_iter: int = 30, tol: float = 1e-4,
                 diffuse_percentile: float = 5.0, n_eta: int = 16, chunk: int = 2048,
                 raster: int = 32, close: int = 1, init=None, eta=None, min_samples: int = 16,
                 n_lobes: int | str = 1, sweeps: int = 10, warm_sweeps: int = 6,
                 dim_fraction: float = 0.25, eta_rounds: int = 2, diffuse: str = "prior",
                 eta_tolerance: float = ETA_TOLERANCE, diffuse_start: str = "ggx",
                 progress: bool = False):
        self.grid, self.n_iter, self.tol = grid, n_iter, tol
        self.diffuse_percentile, self.n_eta, self.chunk = diffuse_percentile, n_eta, chunk
        self.raster, self.close, self.init, self.eta = raster, close, init, eta
        self.min_samples, self.progress, self.n_lobes = min_samples, progress, n_lobes
        self.sweeps, self.warm_sweeps = sweeps, warm_sweeps
        self.dim_fraction, self.eta_rounds = dim_fraction, eta_rounds
        self.eta_tolerance = eta_tolerance
        if diffuse not in ("prior", "percentile"):
            raise ValueError(f"diffuse must be 'prior' or 'percentile', got {diffuse!r}")
        self.diffuse = diffuse
        if diffuse_start not in ("ggx", "percentile"):
            raise ValueError(f"diffuse_start must be 'ggx' or 'percentile', got {diffuse_start!r}")
        self.diffuse_start = diffuse_start
        if n_lobes != "auto" and not (isinstance(n_lobes, (int, np.integer)) and n_lobes >= 1):
            raise ValueError(f"n_lobes must be a positive integer or 'auto', got {n_lobes!r}")

    # -- public -------------------------------------------------------------------------
    def fit(self, samples: TexelSamples, base_tables=None) -> "PartialNDFFit":
        """Fit every texel of ``samples``; ``base_tables`` (N, nt, nphi), if given, are
        completed tables: σ starts from them and they replace the lobe in the
        unobserved bins (used by :func:`refit`)."""
        n = samples.n_texels
        g = self.grid
        self.tables_ = np.empty((n, *g.shape), np.float32)
        self.observed_ = np.zeros((n, *g.shape), bool)
        self.sampled_ = np.zeros((n, *g.shape), bool)
        self.ks_, self.albedo_ = np.zeros((n, 3)), np.zeros((n, 3))
        self.eta_, self.ok_ = np.zeros(n), np.zeros(n, bool)
        self.lobe_ = np.zeros((n, 2 if self.n_lobes == "auto" else self.n_lobes, 6))
        self.lobe_count_ = np.zeros(n, np.int64)
        histories, self.phase_histories_ = [], []
        fixed = None if self.eta is None else np.broadcast_to(np.asarray(self.eta, np.float64), (n,))
        starts = range(0, n, self.chunk)
        if self.progress:
            from tqdm import tqdm
            starts = tqdm(starts, desc="fitting texels", unit="chunk", leave=False)
        for a in starts:
            sel = slice(a, min(a + self.chunk, n))
            base = None if base_tables is None else np.asarray(base_tables)[sel]
            histories.append(self._fit_chunk(samples.subset(sel), sel, base,
                                             None if fixed is None else fixed[sel]))
        m = max(len(h) for h in histories)
        w = np.array([min(self.chunk, n - a) for a in range(0, n, self.chunk)], float)
        padded = np.array([np.pad(h, (0, m - len(h))) for h in histories])
        self.history_ = (w @ padded) / w.sum()
        self.n_iter_ = m
        return self

    # -- one chunk ------------------------------------------------------------------------
    def _prepare(self, s: TexelSamples) -> _Chunk:
        g = self.grid
        wi, wo = s.wi.astype(np.float64), s.wo.astype(np.float64)
        h, cos_d = half_vectors(wi, wo)
        valid = s.valid & (wi[..., 2] > 0) & (h[..., 2] > 0)
        feats, cos4 = slope_features(h)
        idx, w = ops.bilinear_stencil(ops.NP, *g.continuous_coords(h), g.n_theta, g.n_phi)
        splat = Splat((idx, w), g.size)
        wsum = splat.weights(valid.astype(np.float64))
        return _Chunk(s.rho.astype(np.float64), valid, h, cos_d,
                      np.ascontiguousarray(feats.transpose(1, 0, 2)), feats, cos4, splat,
                      SigmaLookup(g, wi, wo), observed_region(g, h, valid, self.raster, self.close),
                      wsum > 0, Splat(disk_stencil(h, FILL_RASTER), FILL_RASTER ** 2),
                      np.full((s.n_texels, 3), np.nan))

    def _initial_tables(self, n):
        if self.init is None:
            return None
        t = np.asarray(self.init, np.float64).reshape(-1, self.grid.size)
        return np.broadcast_to(self.grid.normalise(t), (n, self.grid.size))

    def _fit_chunk(self, s: TexelSamples, sel, base_tables, fixed_eta):
        """Rounds of [η search (except in round 0), then the σ/D fixed-point iteration at
        that η until the tables change by less than ``tol``]. η is held during each
        iteration: searching it while σ, a_d and the lobes are still moving lets the
        search wander into wrong (η, lobe) basins."""
        g = self.grid
        c = self._prepare(s)
        q, n = c.valid.shape
        ok = c.valid.sum(0) >= self.min_samples
        diffuse = self._initial_diffuse(s, c, np.full(n, self.n_lobes == 1))
        hold = np.zeros(n, bool)
        base = None if base_tables is None else self._normalised(base_tables, n)
        tables = self._initial_tables(n)
        if tables is None and base is not None:
            tables = base
        eta = np.full(n, ETA_START) if fixed_eta is None else np.array(fixed_eta, np.float64)
        history, phases, prev, lobe = [], [], None, None
        rounds = 1 if fixed_eta is not None else 1 + self.eta_rounds
        for rnd in range(rounds):
            if rnd > 0:
                if rnd == 1:
                    if lobe.counts is not None:
                        c.counts = lobe.counts      # the lobe count is chosen once, at η = ETA_START
                    if self.diffuse == "prior":
                        single = c.counts == 1 if c.counts is not None else np.full(n, lobe.beta.shape[1] == 1)
                        if c.counts is not None:
                            diffuse = self._initial_diffuse(s, c, single, diffuse)
                        hold, diffuse = self._hold_broad(c, lobe, single, diffuse)
                        _, _, p = self._specular(c, diffuse, sig_i, sig_o)
                floor = noise_misfit(e, prior_s, self._signal_weight(c, e))
                eta = self._search_eta(c, p, lobe, eta, floor, coarse=(rnd == 1))
            phase = []
            for it in range(self.n_iter):
                sig_i, sig_o = (np.ones((q, n)), np.ones(n)) if tables is None else c.sigma(tables)
                spec, y, p = self._specular(c, diffuse, sig_i, sig_o)
                fres = ops.fresnel_normalised(ops.NP, c.cos_d, eta[None])
                e = p / fres                                          # k_s D at the samples
                lobe = self._prior(c, e, lobe)
                tables_new, ks_y, prior_s = self._tabulate(c, e, lobe, base)
                tables_new = np.where(ok[:, None], tables_new, self._default[None])
                if prev is not None:
                    num = np.linalg.norm(tables_new - prev, axis=1)
                    phase.append(float(np.mean(num / np.maximum(np.linalg.norm(prev, axis=1), 1e-30))))
                prev = tables = tables_new
                chroma = self._chroma(spec, y, c.valid)
                ks = ks_y[:, None] * chroma
                if self.diffuse == "prior":
                    diffuse = np.where(hold[:, None], diffuse, self._diffuse(c, prior_s, chroma, eta, sig_i, sig_o))
                if phase and phase[-1] < self.tol:
                    break
            history += phase
            phases.append(np.array(phase))
        self.tables_[sel] = tables.reshape(n, *g.shape)
        self.observed_[sel] = (c.region & ok[:, None]).reshape(n, *g.shape)
        self.sampled_[sel] = (c.sampled & ok[:, None]).reshape(n, *g.shape)
        self.ks_[sel] = np.where(ok[:, None], ks, 0.0)
        self.eta_[sel] = np.where(ok, eta, ETA_START)
        self.albedo_[sel] = np.clip(np.pi * diffuse, 0.0, 1.0)
        self.ok_[sel] = ok
        if lobe is not None:
            self.lobe_[sel] = lobe.beta
            self.lobe_count_[sel] = (lobe.counts if lobe.counts is not None
                                     else np.full(n, lobe.beta.shape[1]))
        self.phase_histories_.append(phases)
        return np.array(history)

    @staticmethod
    def _specular(c, diffuse, sig_i, sig_o):
        """ρ_s = ρ − a_d/π (Q, N, 3), its luminance Y and P = 4 Y σ(i) σ(o) = k_s F̂ D
        at the samples (docs/method.md §5.3-5.4)."""
        spec = np.where(c.valid[..., None], c.rho - diffuse[None], 0.0)
        y = spec @ LUMINANCE
        return spec, y, 4.0 * y * sig_i * sig_o[None]

    def _initial_diffuse(self, s: TexelSamples, c: _Chunk, single, current=None):
        """a_d/π to start from (N, 3). For texels whose prior is a ``single`` lobe, with
        ``diffuse_start`` "ggx": the albedo of a per-texel anisotropic GGX fit
        (fitter.baselines, kept in ``c.ggx_diffuse``), whose rigid lobe separates a
        broad lobe from the diffuse part where the fixed point of :meth:`_diffuse` moves
        a_d only slowly (from a percentile start, k_s of an α = 0.7 GGX was 27 % off
        after the iterations; see also :meth:`_hold_broad`). For the others (GGX cannot
        fit a satin's two lobes): ``current``, or a low percentile of ρ (docs/method.md §5.2).
        With "auto" lobes the single-lobe texels restart from the GGX albedo once their
        count is chosen (end of round 0); a GGX start before the choice misleads it on
        satin texels."""
        if current is None:
            current = np.stack([masked_quantile(c.rho[..., k], c.valid, self.diffuse_percentile / 100)
                                for k in range(3)], -1)
        d = np.maximum(np.nan_to_num(current), 0.0)
        if self.diffuse_start == "ggx" and np.any(single):
            from .baselines import AnisotropicGGX

            ggx = AnisotropicGGX().fit(s.subset(np.flatnonzero(single)))
            d[single] = c.ggx_diffuse[single] = np.maximum(np.nan_to_num(ggx.params_["albedo"] / np.pi), 0.0)
        return d

    def _hold_broad(self, c: _Chunk, lobe: LobeFit, single, diffuse):
        """Texels whose prior is a ``single`` lobe wider than BROAD_LOBE that explains
        their data (misfit < BROAD_LOBE_MISFIT), with a GGX albedo: there the dimmest
        samples still hold much of the lobe, and the fixed point of :meth:`_diffuse`
        cannot split it from a_d (a_d drifts, and k_s with it, along a flat valley of
        the misfit). Those texels hold the GGX albedo, whose rigid lobe shape makes the
        split: returns the mask and the diffuse with it. A single lobe stretched over
        two (a satin texel that looks single from this view) fits badly, and there the
        GGX albedo is no better than the fixed point."""
        hold = (single & (lobe_width(lobe.beta[:, 0]) > BROAD_LOBE) & (lobe.residual < BROAD_LOBE_MISFIT)
                & np.isfinite(c.ggx_diffuse[:, 0]))
        return hold, np.where(hold[:, None], c.ggx_diffuse, diffuse)

    def _normalised(self, tables, n):
        """Tables (n, size) normalised; all-zero or non-finite ones (e.g. a texel that
        synthesis could not reach) replaced by the default table."""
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

    # -- the steps -------------------------------------------------------------------------
    def _signal_weight(self, c, e):
        """1 for bright samples, falling linearly below 1% of the texel's peak, 0 below
        SIGNAL_FLOOR: dim samples' relative errors are dominated by the diffuse part."""
        emax = np.max(np.where(c.valid, e, 0.0), axis=0, keepdims=True)
        r = e / np.maximum(emax, 1e-300)
        return np.where(c.valid & (r > SIGNAL_FLOOR), np.clip(r / 0.01, 0.0, 1.0), 0.0)

    def _search_eta(self, c, p, lobe, eta, floor, coarse: bool):
        """η per texel (docs/method.md §5.7, with the prior of the module docstring): the
        largest η for which E = P / F̂(η) is explained by the prior to within
        ETA_TOLERANCE of the best misfit above the noise ``floor`` (:func:`noise_misfit`;
        :func:`conservative_eta`). With ``coarse``: a
        log-spaced grid over [ETA_LOW, ETA_HIGH], then 9 values spanning the chosen
        one's neighbours; otherwise 9 values around the current η. Every candidate's
        lobes start from the converged ones."""
        n = p.shape[1]
        t_coarse = np.log(eta_candidates(self.n_eta) - 1.0)
        step = t_coarse[1] - t_coarse[0]
        centre = np.log(eta - 1.0)
        if coarse:
            t = np.repeat(t_coarse[:, None], n, 1)
            res = self._eta_residuals(c, p, t, lobe)
            centre = conservative_eta(t, res, self.eta_tolerance, floor, refine=False)
        t = centre[None] + np.linspace(-step, step, 9)[:, None]
        res = self._eta_residuals(c, p, t, lobe)
        return np.clip(1.0 + np.exp(conservative_eta(t, res, self.eta_tolerance, floor)),
                       ETA_LOW, ETA_HIGH)

    def _eta_residuals(self, c, p, t, warm):
        """Misfit of the prior for η = 1 + exp(t), t (K, N) per texel: (K, N)."""
        res = np.empty(t.shape)
        for k in range(len(t)):
            fres = ops.fresnel_normalised(ops.NP, c.cos_d, 1.0 + np.exp(t[k])[None])
            res[k] = self._prior(c, p / fres, warm, search=True).residual
        return res

    def _prior(self, c, e, warm=None, search=False) -> LobeFit:
        """The shape prior for estimates ``e`` = k_s D at the samples: fitted lobes
        (warm-started from ``warm``) with their misfit (:func:`lobe_misfit`). The same
        prior serves in :func:`refit`; the completed tables there only supply σ and the
        unobserved bins (see :meth:`_tabulate`)."""
        w = self._signal_weight(c, e)
        sweeps = self.sweeps if warm is None or search else self.warm_sweeps
        if self.n_lobes == "auto":
            init = None if warm is None else (warm.pair if warm.pair is not None else warm.beta)
            lobe = fit_lobes_auto(e, w, c.feats_t, c.feats_q, c.cos4, c.counts, sweeps, init)
        else:
            lobe = fit_lobes(e, w, c.feats_t, c.feats_q, c.cos4, self.n_lobes, sweeps=sweeps,
                             init=None if warm is None else warm.beta)
        return lobe

    def _tabulate(self, c, e, lobe, base):
        """Table of k_s D: prior × push-pulled ratio inside the observed region, the prior
        (or, in :func:`refit`, the completed table) outside; then k_s = ∫ P (h·n) dω and
        D = P / k_s (docs/method.md §5.6)."""
        g = self.grid
        prior_s = lobe.evaluate(c.feats_q, c.cos4)
        prior_b = lobe.evaluate_shared(*slope_features(g.centre_directions.reshape(-1, 3)))
        use = c.valid & (prior_s > 0)
        ratio = np.where(use, e / np.where(use, prior_s, 1.0), 0.0)
        sw = self._signal_weight(c, e) * use
        polar, den = c.splat(ratio, sw)
        filled = self._fill_holes(c, polar, np.minimum(den / FULL_WEIGHT, 1.0), ratio, sw)
        has = filled > 0
        ratio_b = np.where(c.region & has, filled, 1.0)
        tables = np.maximum(prior_b * ratio_b, 0.0)
        if base is not None:
            # After synthesis (refit): unobserved bins from the completed table, scaled to
            # the re-fitted observed bins by least squares over the observed region.
            r = c.region
            scale = np.sum(np.where(r, tables * base, 0.0), 1) / np.maximum(
                np.sum(np.where(r, base * base, 0.0), 1), 1e-300)
            tables = np.where(r, tables, scale[:, None] * base)
        ks_y = tables @ g.normalisation_weights
        return tables / np.maximum(ks_y, 1e-300)[:, None], ks_y, prior_s

    def _fill_holes(self, c, polar, weight, ratio, sw):
        """Bins of little sample weight (``weight`` < 1) blend towards the ratio filled
        over the projected disk (:func:`fill_on_disk`)."""
        return weight * polar + (1.0 - weight) * fill_on_disk(self.grid, c.splat_disk, ratio, sw)

    @staticmethod
    def _chroma(spec, y, valid):
        """RGB ratio of the specular part (docs/method.md §5.3), least squares against Y, scaled
        so that its luminance is 1 (then k_s = k_s,Y · chroma)."""
        w = np.where(valid & (y > 0), y, 0.0)
        num = np.einsum("qn,qnc->nc", w, spec)
        den = np.sum(w * y, 0)
        chroma = np.where(den[:, None] > 0, num / np.maximum(den, 1e-300)[:, None], 1.0)
        chroma = np.maximum(chroma, 0.0)
        lum = chroma @ LUMINANCE
        return np.where(lum[:, None] > 0, chroma / np.maximum(lum, 1e-300)[:, None], 1.0)

    def _diffuse(self, c, prior_s, chroma, eta, sig_i, sig_o):
        """a_d/π = median of ρ − predicted specular over the dimmest ``dim_fraction`` of the samples
        (docs/method.md §5.2). The prediction is the smooth prior (lobe or base table), not the
        data-interpolating table: that one would absorb any constant offset, so that every
        a_d would be a fixed point. Taking the dimmest samples keeps a misfit of the prior at the
        peak out of the estimate."""
        fres = ops.fresnel_normalised(ops.NP, c.cos_d, eta[None])
        spec_y = np.where(c.valid, fres * prior_s / (4.0 * sig_i * sig_o[None]), np.nan)
        dim = c.valid & (spec_y <= masked_quantile(spec_y, c.valid, self.dim_fraction))
        resid = c.rho - np.nan_to_num(spec_y)[..., None] * chroma[None]
        diffuse = np.stack([masked_quantile(resid[..., k], dim, 0.5) for k in range(3)], -1)
        return np.maximum(np.nan_to_num(diffuse), 0.0)


def refit(samples: TexelSamples, completed_tables, grid: NDFGrid = DEFAULT_GRID,
          **kwargs) -> PartialNDFFit:
    """Method.md §5 step 5 after synthesis: σ from the ``completed_tables`` (N, nt, nphi)
    (its first pass; then from the updated tables), the observed bins, k_s, η and a_d
    re-fitted, and the unobserved bins taken from the completed tables (scaled to the
    observed ones) instead of the fallback lobe; k_s normalises the completed table."""
    return PartialNDFFit(grid, **kwargs).fit(samples, base_tables=completed_tables)
