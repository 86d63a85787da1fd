"""Table or lobe: which one predicts a texel's own held-out samples (docs/fitting.md,
"Tabulated or parametric").

A texel's table is its shape prior, the lobe fitted to all its samples
(:mod:`fitter.prior`), times the push-pulled ratio of the samples to that lobe
(docs/method.md §5.6). The ratio carries what no lobe holds (a satin's second lobe,
a flattened peak), but where the samples are few, noisy or misread by the model it
carries their error into the table instead. K-fold cross-validation over the texel's
own samples decides, per texel: the ratio splatted from K − 1 folds predicts the held-out
fold, the lobe alone (ratio 1) predicts it too, and both errors are summed over the folds
in image radiance (the sample's E error × F̂ n·i / (4 σ(i) σ(o))). A second
parametric candidate is the texel's joint GGX fit (:mod:`fitter.joint_lobe`: a_d, k_s,
α_u, α_v, ψ and η fitted together on the radiance), with several cameras and a free η. A texel
whose table predicts worse than the better of the two on every fold takes it (a
candidate that wins some folds and loses others is a tie, and the table stays), with the
flag ``parametric`` (:data:`microfacet.material.FIT_FLAGS`): the shape prior's lobe in its
observed region, its unobserved bins what the fit puts there (the lobe, then synthesis's
completion); the joint fit whole, with its a_d, k_s and η: it is a model of the whole NDF,
fitted to every camera's radiance, and a completion fitted to other texels' tables,
spliced onto it, changed its σ and its normalisation (on `paper_white`, 24² texels, 2.9 dB
of held-out lights). The lobe itself is fitted to
every fold: it has a handful of parameters against the table's thousands of bins, so its
advantage from seeing the held-out fold is small, and it is the model the table must beat.

The folds: with several cameras, each camera's samples are one fold, so the test is the
one users judge a fit by, a view the fit did not see; with one camera, every K-th light.
"""
from __future__ import annotations

import numpy as np

from microfacet import ops

from .joint_lobe import joint_fold_errors, joint_tables
from .prior import signal_weight
from .samples import several_cameras
from .splat import held_out_table_errors

#: Folds of the cross-validation with one camera: the samples of every K-th light.
K_FOLDS = 4


def sample_folds(q: int, camera=None, k: int = K_FOLDS) -> np.ndarray:
    """The fold (Q,) of each of ``q`` samples: its camera (``camera`` (Q,), where there
    are several), else every ``k``-th light, interleaved so that every fold spans the
    whole gantry travel."""
    if several_cameras(camera):
        return np.asarray(camera)
    return np.arange(q) % k


def lobe_ratio(valid, e, prior_s):
    """The ratio (Q, N) of the estimates ``e`` = k_s D to the lobe's ``prior_s`` at the
    samples, and its splatting weight (:func:`fitter.prior.signal_weight`; 0 where the
    lobe vanishes): what the table splats (docs/method.md §5.6)."""
    use = valid & (prior_s > 0)
    return np.where(use, e / np.where(use, prior_s, 1.0), 0.0), signal_weight(valid, e) * use


def held_out_errors(grid, c, e, prior_s, scale, folds):
    """Squared errors (F, N) on each of the F held-out folds of the table (lobe × ratio
    splatted without the fold) and of the lobe alone.

    Parameters
    ----------
    grid : NDFGrid
        The tables' layout.
    c : chunk inputs of :class:`fitter.partial.PartialNDFFit`
        ``valid``, ``splat``, ``splat_disk`` and ``region``.
    e, prior_s : ndarray, (Q, N)
        E = k_s D at the samples, and the lobe's E there.
    scale : ndarray, (Q, N)
        A sample's radiance per unit of E: F̂ n·i / (4 σ(i) σ(o)).
    folds : ndarray of int, (Q,)
        The fold of each sample (:func:`sample_folds`).
    """
    ratio, weight = lobe_ratio(c.valid, e, prior_s)
    scale = np.where(c.valid, scale, 0.0)
    err_table = held_out_table_errors(grid, c.splat, c.splat_disk, ratio, weight, folds, c.region, prior_s, e, scale)
    err_lobe = [np.sum(np.where((folds == f)[:, None], scale * (prior_s - e), 0.0) ** 2, 0) for f in np.unique(folds)]
    return err_table, np.array(err_lobe)


#: The candidates of the held-out choice, in the order of the errors' first axis.
TABLE, LOBE, JOINT = 0, 1, 2


def table_errors(grid, c, r, fresnel) -> np.ndarray:
    """Held-out errors (2, F, N) of the table and of the shape prior's lobe
    (:func:`held_out_errors`, folds ``c.folds``) of the last round ``r``.

    Parameters
    ----------
    grid : NDFGrid
        The tables' layout.
    c, r : chunk inputs and last round of :class:`fitter.partial.PartialNDFFit`
    fresnel : ndarray, (Q, N)
        F̂(i·h; η) at the samples.
    """
    sig_i, sig_o = r.sigma
    scale = fresnel * c.cos_i / (4.0 * sig_i * sig_o)
    return np.array(held_out_errors(grid, c, r.e, r.prior_s, scale, c.folds))


def choose_model(errors) -> np.ndarray:
    """(N,) the candidate each texel renders: TABLE, LOBE or JOINT (the rows of
    ``errors`` (M, F, N), held-out errors per fold). A parametric candidate may take the
    texel if it predicts better than the table on every fold (a split verdict keeps the
    table); of those that may, the one with the smaller total does."""
    errors = np.asarray(errors)
    beats = np.all(errors[1:] < errors[TABLE][None], axis=1)                # (M − 1, N)
    total = np.where(beats, errors[1:].sum(1), np.inf)
    return np.where(beats.any(0), 1 + np.argmin(total, axis=0), TABLE)


def with_lobe(parametric, r, lobe_tables, lobe_ks_y):
    """Tables (N, size) and k_s (N, 3) of the round ``r`` with the texels ``parametric``
    taking ``lobe_tables`` (normalised; the lobe in the observed region) and their k_s
    the lobe's integral ``lobe_ks_y`` in the table's colour."""
    tables = np.where(parametric[:, None], lobe_tables, r.tables)
    ks_y = r.ks @ ops.LUMINANCE
    colour = r.ks / np.where(ks_y > 0, ks_y, 1.0)[:, None]
    return tables, np.where(parametric[:, None], lobe_ks_y[:, None] * colour, r.ks)


def with_joint(joint, model, joint_d, tables, ks, eta, diffuse):
    """Tables (N, size), k_s (N, 3), η (N,) and a_d/π (N, 3) with the texels ``joint``
    taking their joint fit ``model`` (:mod:`fitter.joint_lobe`): its normalised tables
    ``joint_d``, its k_s, η and albedo."""
    p, j = model.params_, joint[:, None]
    return (np.where(j, joint_d, tables), np.where(j, p["ks"], ks),
            np.where(joint, p["eta"], eta), np.where(j, p["albedo"] / np.pi, diffuse))


def held_out_choice(grid, s, c, r, fresnel, lobe_tables):
    """Step 8 of :class:`fitter.partial.PartialNDFFit`: each texel's candidate
    (:func:`choose_model`) and the chunk's tables (N, size), k_s (N, 3), η (N,) and a_d/π
    (N, 3) with it. The joint fit ``c.joint`` is a candidate where the chunk has one
    (several cameras: one view cannot fix η) for the texels ``c.joint_candidates``: where
    its own η is determined (:func:`fitter.joint_lobe.eta_determined`), or, at a held η,
    where the partial fit's was (:class:`fitter.partial.PartialNDFFit`'s ``joint_texels``).

    Parameters
    ----------
    grid : NDFGrid
        The tables' layout.
    s : TexelSamples
        The chunk's samples (for the joint fit's errors).
    c, r : chunk inputs and last round of :class:`fitter.partial.PartialNDFFit`
    fresnel : ndarray, (Q, N)
        F̂(i·h; η) at the samples, η of the round.
    lobe_tables : callable
        () → the lobe's tables (N, size) and k_s luminance (N,), computed only if a
        texel takes its lobe.
    """
    errors, fit = table_errors(grid, c, r, fresnel), c.joint
    if fit is not None:
        joint_errors = np.where(c.joint_candidates, joint_fold_errors(s, c.valid, c.folds, fit), np.inf)
        errors = np.concatenate([errors, joint_errors[None]])
    model = np.where(c.ok, choose_model(errors), TABLE).astype(np.int8)
    tables, ks, eta, diffuse = r.tables, r.ks, r.start.eta, r.diffuse
    if (model == LOBE).any():
        tables, ks = with_lobe(model == LOBE, r, *lobe_tables())
    if (model == JOINT).any():
        tables, ks, eta, diffuse = with_joint(model == JOINT, fit, joint_tables(grid, fit), tables, ks, eta,
                                              diffuse)
    return model, tables, ks, eta, diffuse
