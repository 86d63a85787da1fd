"""One η for the texels of one material (docs/method.md §5.7, and §4 on why a single view
cannot fix η per texel; docs/fitting.md, "One η per material").

η is a property of the material (its coating's index), not of the texel, and a texel's
own estimate is noisy: with two cameras its joint GGX fit measures η where the GGX form
explains its grazing rise and runs to a bound where it does not, and the conservative
rule of :mod:`fitter.eta_search` then guesses from the shape prior, scattering to the
ends of the range. Two ways to share it over the texels of each material (a cluster,
:func:`material_clusters`):

- the **median** of the texels' own estimates, in log(η − 1) (:func:`pool_estimates`,
  ``fit``'s default with several cameras): what the pipeline's refit holds. A stray
  texel or the 30 % at a bound do not move it, where a mean (or a least-squares fit
  weighting every texel by its size) would.
- the **profile likelihood** of the texels' misfits (:func:`pool_over_materials`,
  ``fit --pool-eta``): every texel's misfit of the prior on a common grid of η
  (:func:`fitter.eta_search.eta_candidates`, log-spaced in η − 1); with a noise level of
  its own for every texel (the prior fits some texels far worse than others, a satin's
  half-hidden second lobe, say), the profile likelihood of η is, up to constants,
  −Σ_texels log misfit(η) (each texel's misfit is a mean square), so every texel counts
  by the shape of its curve and not by its size. The minimum of Σ log misfit is refined
  by a parabola through it. It is the prior's criterion, so it suits in-model samples
  (the demo's satin), not measured ones (docs/roundtrip.md).
"""
from __future__ import annotations

import numpy as np

from microfacet.ops import LUMINANCE

from .eta_search import eta_candidates

#: How the texels of one material share η (``fit --eta-pooling``; docs/fitting.md):
#: the median of their own estimates (:func:`pool_estimates`), the profile likelihood of
#: their misfits (:func:`pool_over_materials`), or not at all.
ETA_POOLING = ("median", "likelihood", "none")


def material_clusters(features, n_clusters: int = 1, seed: int = 0) -> np.ndarray:
    """Labels (N,) grouping texels into ``n_clusters`` materials by k-means on
    standardised ``features`` (N, F), e.g. log albedo and log k_s; one cluster: all zero."""
    features = np.asarray(features, np.float64)
    n = len(features)
    if n_clusters <= 1 or n <= n_clusters:
        return np.zeros(n, np.int64) if n_clusters <= 1 else np.arange(n)
    from sklearn.cluster import KMeans

    f = np.nan_to_num(features)
    f = (f - f.mean(0)) / np.maximum(f.std(0), 1e-12)
    return KMeans(n_clusters, n_init=4, random_state=seed).fit_predict(f).astype(np.int64)


def _parabola_minimum(t, total):
    """The minimum of ``total`` over the ascending grid ``t``, refined by a parabola
    through the smallest value and its neighbours (held inside the grid)."""
    k = int(np.argmin(total))
    if k == 0 or k == len(t) - 1:
        return float(t[k])
    r0, r1, r2 = total[k - 1], total[k], total[k + 1]
    denom = r0 - 2.0 * r1 + r2
    frac = 0.5 * (r0 - r2) / denom if denom > 0 else 0.0
    return float(t[k] + np.clip(frac, -1.0, 1.0) * (t[k + 1] - t[k]))


def _log_misfit(misfit):
    """log of mean-square misfits, floored so an exact fit (misfit 0) stays finite."""
    return np.log(np.maximum(misfit, 1e-12))


def pooled_eta(eta_grid, misfit, labels, usable=None) -> tuple[np.ndarray, dict]:
    """η per texel: for each cluster of ``labels``, the η of the smallest Σ log misfit over
    its texels (the profile likelihood of the module docstring).

    Parameters
    ----------
    eta_grid : ndarray, (K,)
        The common η candidates, ascending, log-spaced in η − 1.
    misfit : ndarray, (N, K)
        Each texel's misfit of the prior at each candidate.
    labels : ndarray of int, (N,)
        The cluster (material) of each texel.
    usable : ndarray of bool, (N,), optional
        Texels whose misfit counts (fitted, finite); the others get their cluster's η.

    Returns
    -------
    eta : ndarray, (N,)
        The cluster's η for every texel.
    per_cluster : dict
        Per cluster label: its η, its texel count and whether the minimum lies at an end
        of the grid (then the data do not fix η and the end is a bound, not an estimate).
    """
    t = np.log(np.asarray(eta_grid, np.float64) - 1.0)
    misfit = np.asarray(misfit, np.float64)
    labels = np.asarray(labels)
    use = np.isfinite(misfit).all(1) if usable is None else np.asarray(usable, bool) & np.isfinite(misfit).all(1)
    eta = np.empty(len(labels))
    per_cluster = {}
    for c in np.unique(labels):
        members = labels == c
        pick = members & use
        if pick.any():
            total = _log_misfit(misfit[pick]).sum(0)
            tc, at_bound = _parabola_minimum(t, total), int(np.argmin(total)) in (0, len(t) - 1)
        else:                                   # nothing to pool: the middle of the range
            tc, at_bound = float(np.median(t)), True
        eta[members] = 1.0 + np.exp(tc)
        per_cluster[int(c)] = {"eta": float(1.0 + np.exp(tc)), "texels": int(members.sum()),
                               "at_bound": at_bound}
    return eta, per_cluster


def material_features(albedo, ks) -> np.ndarray:
    """What tells one material of a sample from another whatever the texels' orientation:
    the log diffuse albedo (RGB) and the log luminance of k_s, (N, 4)."""
    lum = np.asarray(ks, np.float64) @ LUMINANCE
    return np.log(np.maximum(np.column_stack([albedo, lum]), 1e-4))


def pool_over_materials(res: dict, n_clusters: int = 1, seed: int = 0) -> tuple[np.ndarray, dict]:
    """η per texel from a first pass ``res`` (a stage result with ``eta_misfit`` (N, K),
    ``albedo``, ``ks``, ``ok``): the texels clustered into ``n_clusters`` materials
    (:func:`material_clusters` on :func:`material_features`), each cluster's η by
    :func:`pooled_eta`. Returns the η map and, per cluster, its η, texel count and
    whether its minimum sits at an end of the range."""
    ok = np.asarray(res["ok"], bool)
    if not ok.any():
        raise ValueError("no texel could be fitted, so there is no η to pool")
    misfit = np.asarray(res["eta_misfit"], np.float64)
    labels = material_clusters(material_features(res["albedo"], res["ks"]), n_clusters, seed)
    return pooled_eta(eta_candidates(misfit.shape[1]), misfit, labels, ok)


def median_eta(eta, labels, usable=None) -> tuple[np.ndarray, dict]:
    """η per texel: for each cluster of ``labels``, the median of its ``usable`` texels'
    own estimates ``eta`` (N,), taken in log(η − 1) (the scale of the η search), so an end
    of the range or a stray texel does not move it. Returns the η map and, per cluster,
    its η, texel count and the spread of the estimates (their 25th and 75th percentiles)."""
    eta = np.asarray(eta, np.float64)
    labels = np.asarray(labels)
    t = np.log(np.maximum(eta, 1.0 + 1e-9) - 1.0)
    use = np.isfinite(t) if usable is None else np.asarray(usable, bool) & np.isfinite(t)
    out = np.empty(len(labels))
    per_cluster = {}
    for c in np.unique(labels):
        members = labels == c
        pick = members & use
        tc = np.percentile(t[pick], [25, 50, 75]) if pick.any() else np.full(3, np.median(t))
        out[members] = 1.0 + np.exp(tc[1])
        per_cluster[int(c)] = {"eta": float(1.0 + np.exp(tc[1])), "texels": int(members.sum()),
                               "estimates_25_75": [float(1.0 + np.exp(x)) for x in tc[[0, 2]]]}
    return out, per_cluster


def pool_estimates(res: dict, n_clusters: int = 1, seed: int = 0) -> tuple[np.ndarray, dict]:
    """η per texel from a fit ``res`` (a stage result with ``eta``, ``albedo``, ``ks``,
    ``ok``): the texels clustered into ``n_clusters`` materials as in
    :func:`pool_over_materials`, each cluster's η the median of its texels' own
    (:func:`median_eta`)."""
    ok = np.asarray(res["ok"], bool)
    if not ok.any():
        raise ValueError("no texel could be fitted, so there is no η to pool")
    labels = material_clusters(material_features(res["albedo"], res["ks"]), n_clusters, seed)
    return median_eta(res["eta"], labels, ok)


def pooled_eta_lines(pooled) -> list[str]:
    """One line per material whose texels share η, from the per-cluster record of
    :func:`pool_estimates` or :func:`pool_over_materials` (a fit's ``pooled_eta``)."""
    out = []
    for label, c in (pooled or {}).items():
        spread = (f", its texels' own estimates {c['estimates_25_75'][0]:.2f}–{c['estimates_25_75'][1]:.2f} "
                  "(25th–75th percentile)" if "estimates_25_75" in c else "")
        bound = ", at an end of the range (not determined by the data)" if c.get("at_bound") else ""
        out.append(f"η of material {label}: {c['eta']:.3f} for {c['texels']} texels{spread}{bound}")
    return out
