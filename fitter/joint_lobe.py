"""The texel's own parametric fit: one anisotropic GGX lobe whose a_d, k_s (RGB), α_u,
α_v, ψ and η are fitted together by bounded least squares on the image radiance of all
the texel's samples, every camera's (docs/fitting.md, "Tabulated or parametric").

It is the per-texel GGX baseline (:class:`fitter.ggx_baseline.AnisotropicGGX`: the model of
docs/method.md §2 with Smith's σ of the GGX NDF), here a candidate of the held-out choice
of :mod:`fitter.validation`: where a view the fit did not see is predicted better by these
seven numbers than by the table, the texel renders them. Unlike the shape prior of
:mod:`fitter.prior`, which is fitted to the estimates of k_s D at the η of the per-texel η
rule, its η and its split of a_d from k_s are chosen by the radiance itself; with two
views they are determined (docs/method.md §4).

Its errors on each fold are those of the fit to all samples, as for the shape prior's
lobe (:func:`joint_fold_errors` says why).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from microfacet import analytic, ops
from microfacet.grid import NDFGrid, rotate_z

from .ggx_baseline import GGX_ETA_RANGE, AnisotropicGGX
from .samples import TexelSamples, several_cameras


def fit_joint_lobe(samples: TexelSamples, valid, eta=None) -> AnisotropicGGX:
    """The joint GGX fit of each texel of ``samples`` to its ``valid`` (Q, N) samples; η
    fitted, or held at ``eta`` (a float or (N,)) where the fit is given it."""
    return AnisotropicGGX(eta=eta).fit(replace(samples, valid=valid))


def joint_fold_errors(samples: TexelSamples, valid, folds, model: AnisotropicGGX) -> np.ndarray:
    """Squared errors (F, N) of the image radiance's luminance of the joint fit ``model``
    on each fold's ``valid`` (Q, N) samples (folds (Q,):
    :func:`fitter.validation.sample_folds`).

    The fit has seen every fold, as the shape prior's lobe has (:mod:`fitter.validation`
    says why that is fair for a model of a few parameters). A refit without the fold
    would not be: with two cameras, one camera alone cannot fix η or the split of a_d
    from k_s (docs/method.md §4), and the refit predicts the other view 3–5 times worse
    than either the table or the lobe."""
    rho = np.nan_to_num(np.asarray(samples.rho, np.float64)) @ ops.LUMINANCE
    cos_i = np.clip(np.asarray(samples.wi, np.float64)[..., 2], 0.0, 1.0)
    pred = model.predict(samples.wi, samples.wo) @ ops.LUMINANCE
    err = np.where(valid, cos_i * (pred - rho), 0.0) ** 2
    return np.array([err[folds == f].sum(0) for f in np.unique(folds)])


def eta_determined(model: AnisotropicGGX, margin: float = 1e-3) -> np.ndarray:
    """(N,) bool: the joint fit's η lies inside GGX_ETA_RANGE (by ``margin``, relative in
    log(η − 1)). An η at an end of the range is one the data did not fix (the fit ran to
    the bound to lose, or to keep, the whole Fresnel rise); such a lobe's Fresnel factor
    extrapolates beyond the views it was fitted to as the bound says, not as the
    material does, and it is no candidate (:func:`fitter.validation.held_out_choice`)."""
    lo, hi = np.log(np.asarray(GGX_ETA_RANGE) - 1.0)
    t = np.log(np.maximum(model.params_["eta"] - 1.0, 1e-12))
    return (t > lo + margin * abs(lo)) & (t < hi - margin * abs(hi))


def joint_tables(grid: NDFGrid, model: AnisotropicGGX) -> np.ndarray:
    """The fitted GGX NDFs (N, size) tabulated on ``grid`` at the bin centres (as
    :meth:`NDFGrid.tabulate` does) and normalised, vectorised over texels."""
    p = model.params_
    n = len(p["angle"])
    h = rotate_z(np.broadcast_to(grid.centre_directions.reshape(1, -1, 3), (n, grid.size, 3)),
                 -p["angle"][:, None])
    d = analytic.ggx(h, p["alpha_u"][:, None], p["alpha_v"][:, None])
    d = np.maximum(np.nan_to_num(d), 0.0)
    norm = d @ grid.normalisation_weights
    return d / np.maximum(norm, 1e-300)[:, None]


def chunk_joint_fit(s: TexelSamples, valid, fixed_eta, joint_texels):
    """The chunk's joint GGX fit (:mod:`fitter.joint_lobe`; several cameras) and the texels
    (N,) for which it is a candidate: at a free η, where it determines η; at a fixed
    one, ``joint_texels`` (None: no joint fit)."""
    n = valid.shape[1]
    if not several_cameras(s.camera) or (fixed_eta is not None and (joint_texels is None or not joint_texels.any())):
        return None, np.zeros(n, bool)
    joint = fit_joint_lobe(s, valid, fixed_eta)
    return joint, eta_determined(joint) if fixed_eta is None else np.asarray(joint_texels, bool)


def measured_eta(c, eta):
    """A copy of ``eta`` (N,) with the joint fit's η where it determines η."""
    return np.where(c.joint_candidates, c.joint.params_["eta"], eta) if c.joint is not None else np.array(eta)
