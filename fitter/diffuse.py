"""The diffuse albedo a_d/π of the partial fit (docs/method.md §5.2), and the specular
part it leaves, ρ_s = ρ − a_d/π, with its colour (§5.3).

a_d/π = a low percentile of ρ_q per channel on the first pass (for single-lobe texels
the albedo of an anisotropic GGX fit, :func:`ggx_diffuse`); afterwards the median of
ρ_q − (predicted specular) over the dimmest samples (:func:`prior_diffuse`), which is
unbiased under symmetric noise and exact without noise (GGX-like lobes have long tails,
so min_q ρ_q is biased high). Single-lobe texels with a broad prior (wider than
BROAD_LOBE) keep the GGX albedo: there a_d and the lobe are not separable by the dim
samples (:func:`hold_broad`).
"""
from __future__ import annotations

import numpy as np

from microfacet.ops import LUMINANCE

from . import order_kernels
from .ggx_baseline import AnisotropicGGX
from .prior import LobeFit, lobe_width
from .samples import TexelSamples

#: A single-lobe prior wider than this (GGX √(α_u α_v)) keeps the diffuse albedo of the
#: GGX fit (:func:`hold_broad`): the synthetic α = 0.7 GGX is where the fixed point of
#: a_d was seen to fail. For scale: the prior of paper_white is ≈ 0.6, a single lobe
#: fitted over the two lobes of the demo satin ≤ 0.4, vinyl ≈ 0.1.
BROAD_LOBE = 0.5
#: ... and only where that lobe explains the data: :func:`fitter.prior.lobe_misfit` below
#: this (a relative RMS misfit of ≈ 20 %). Paper's is ≈ 0.003; a single lobe stretched
#: over the two lobes of a satin texel ≈ 0.5.
BROAD_LOBE_MISFIT = 0.05


def masked_quantile(a, mask, q):
    """Per-column quantile ``q`` of ``a`` (Q, N) over the rows where ``mask`` (linear
    interpolation, as ``numpy.quantile``); NaN for a column with none. Compiled
    (:func:`fitter.order_kernels.masked_quantile`): numpy's nanquantile loops over
    columns, and a sort of the whole array costs more than the two order statistics."""
    return order_kernels.masked_quantile(np.asarray(a, np.float64), np.asarray(mask, bool), float(q))


def percentile_diffuse(rho, valid, percentile: float):
    """The paper's first a_d/π (N, 3): the ``percentile`` (in %) of ρ (Q, N, 3) per channel
    over the ``valid`` samples; NaN for a texel with none."""
    return np.stack([masked_quantile(rho[..., k], valid, percentile / 100) for k in range(3)], -1)


def ggx_diffuse(samples: TexelSamples, albedo=None, start=None):
    """a_d/π (N, 3) of a per-texel anisotropic GGX fit (:class:`fitter.ggx_baseline.AnisotropicGGX`),
    whose rigid lobe separates a broad lobe from the diffuse part where the fixed point
    of :func:`prior_diffuse` moves a_d only slowly (from a percentile start, k_s of an
    α = 0.7 GGX was 27 % off after the iterations; see also :func:`hold_broad`).
    ``albedo`` (N, 3): that fit's where it was made already, NaN where not (fitted here);
    ``start`` (N, 4): the fit's θ to start from (AnisotropicGGX's ``start``), or None."""
    albedo = np.full((samples.n_texels, 3), np.nan) if albedo is None else np.array(albedo, np.float64)
    todo = np.flatnonzero(np.isnan(albedo).any(-1))
    if todo.size:
        every = todo.size == samples.n_texels
        albedo[todo] = AnisotropicGGX(start=None if start is None else np.asarray(start)[todo]).fit(
            samples if every else samples.subset(todo)).params_["albedo"]
    return np.maximum(np.nan_to_num(albedo / np.pi), 0.0)


def initial_diffuse(samples: TexelSamples, rho, valid, single, ggx, current=None,
                    percentile: float = 5.0, use_ggx: bool = True, fitted: AnisotropicGGX | None = None,
                    fitted_texels=None, ggx_start=None):
    """a_d/π to start from (N, 3), and the GGX albedo ``ggx`` (N, 3; NaN where not fitted)
    with the ``single`` texels' filled in. For texels whose prior is a ``single`` lobe,
    with ``use_ggx`` (``diffuse_start`` "ggx"): the albedo of a per-texel anisotropic GGX
    fit to ``samples`` (:func:`ggx_diffuse`). For the others (GGX cannot fit a satin's two
    lobes): ``current``, or the ``percentile`` of ρ (docs/method.md §5.2). With "auto"
    lobes the single-lobe texels restart from the GGX albedo once their count is chosen
    (end of round 0); a GGX start before the choice misleads it on satin texels.
    ``fitted``: that GGX fit of every texel of ``samples`` where it was made already (the
    chunk's joint fit, :mod:`fitter.joint_lobe`; each texel's fit is its own, so it is
    the ``single`` texels' fit too), taken for the texels ``fitted_texels`` (N,) bool
    (None: every texel); the others get a fit of their own, so that no texel's start
    depends on which texels share its chunk. ``ggx_start`` (N, 4): θ for the GGX fits
    to start from (:func:`ggx_diffuse`), or None (the grid search)."""
    if current is None:
        current = percentile_diffuse(rho, valid, percentile)
    d = np.maximum(np.nan_to_num(current), 0.0)
    if use_ggx and np.any(single):
        ggx = ggx.copy()
        sel = np.flatnonzero(single)
        made = None
        if fitted is not None:
            take = np.ones(len(sel), bool) if fitted_texels is None else np.asarray(fitted_texels, bool)[sel]
            made = np.where(take[:, None], fitted.params_["albedo"][sel], np.nan)
        d[single] = ggx[single] = ggx_diffuse(samples.subset(sel), made,
                                              None if ggx_start is None else np.asarray(ggx_start)[sel])
    return d, ggx


def hold_broad(lobe: LobeFit, single, diffuse, ggx):
    """Texels whose prior is a ``single`` lobe wider than BROAD_LOBE that explains
    their data (misfit < BROAD_LOBE_MISFIT), with a GGX albedo ``ggx`` (N, 3; NaN where
    not fitted): there the dimmest samples still hold much of the lobe, and the fixed
    point of :func:`prior_diffuse` cannot split it from a_d (a_d drifts, and k_s with it,
    along a flat valley of the misfit). Those texels hold the GGX albedo, whose rigid
    lobe shape makes the split: returns the mask and the diffuse with it. A single lobe
    stretched over two (a satin texel that looks single from this view) fits badly, and
    there the GGX albedo is no better than the fixed point."""
    hold = (single & (lobe_width(lobe.beta[:, 0]) > BROAD_LOBE) & (lobe.residual < BROAD_LOBE_MISFIT)
            & np.isfinite(ggx[:, 0]))
    return hold, np.where(hold[:, None], ggx, diffuse)


def prior_diffuse(rho, valid, spec_y, chroma, dim_fraction: float):
    """a_d/π (N, 3) = median of ρ − predicted specular over the dimmest ``dim_fraction`` of
    the samples (docs/method.md §5.2); ``spec_y`` (Q, N) is the specular luminance the
    smooth prior predicts, ``chroma`` (N, 3) its colour. The prediction is the prior (lobe
    or base table), not the data-interpolating table: that one would absorb any constant
    offset, so that every a_d would be a fixed point. Taking the dimmest samples keeps a
    misfit of the prior at the peak out of the estimate."""
    diffuse = order_kernels.dim_median(np.asarray(rho, np.float64), np.asarray(valid, bool),
                                       np.asarray(spec_y, np.float64), np.asarray(chroma, np.float64),
                                       float(dim_fraction))   # (:func:`fitter.order_kernels.dim_median`)
    return np.maximum(np.nan_to_num(diffuse), 0.0)


def specular_part(rho, valid, diffuse):
    """ρ_s = ρ − a_d/π (Q, N, 3), 0 at invalid samples, and its luminance Y (Q, N) (Rec. 709
    weights), in which the NDF is fitted (docs/method.md §5.3)."""
    spec = np.where(valid[..., None], rho - diffuse[None], 0.0)
    return spec, spec @ LUMINANCE


def specular_chroma(spec, y, valid):
    """RGB ratio of the specular part (docs/method.md §5.3), least squares against Y, scaled
    so that its luminance is 1 (then k_s = k_s,Y · chroma)."""
    w = np.where(valid & (y > 0), y, 0.0)
    num = np.einsum("qn,qnc->nc", w, spec)
    den = np.sum(w * y, 0)
    chroma = np.where(den[:, None] > 0, num / np.maximum(den, 1e-300)[:, None], 1.0)
    chroma = np.maximum(chroma, 0.0)
    lum = chroma @ LUMINANCE
    return np.where(lum[:, None] > 0, chroma / np.maximum(lum, 1e-300)[:, None], 1.0)
