"""η pooled over the texels of a material (fitter.eta_pool) and the fit-quality flags
(fitter.quality)."""
from __future__ import annotations

import numpy as np
import pytest

from fitter.eta_pool import material_clusters, median_eta, pooled_eta
from fitter.eta_search import eta_candidates
from fitter.quality import bounded_parameters, flag_counts
from microfacet.material import FIT_FLAGS


def test_pooled_eta_is_the_minimum_of_the_summed_log_misfits():
    """Each texel's own minimum scatters (one view cannot fix it), the pooled one does not:
    the cluster takes the η where Σ log misfit is smallest, between grid nodes, and a texel
    the prior fits badly (a large misfit) does not outweigh the others."""
    grid = eta_candidates(16)
    t = np.log(grid - 1.0)
    rng = np.random.default_rng(0)
    t_true = np.log(0.5)
    own = t_true + rng.normal(0.0, 1.0, 200)              # per-texel minima, widely spread
    misfit = np.exp(0.5 * (t[None, :] - own[:, None]) ** 2)     # log misfit: quadratics
    misfit[:20] *= 1e4                                         # badly fitted texels
    eta, per = pooled_eta(grid, misfit, np.zeros(200, int))
    assert np.all(eta == eta[0]) and per[0]["texels"] == 200 and not per[0]["at_bound"]
    assert abs(np.log(eta[0] - 1.0) - own.mean()) < 1e-6     # the quadratics' sum is exact
    # a falling misfit has its minimum at the end: that is a bound, and it says so
    eta, per = pooled_eta(grid, np.tile(np.exp(-t), (5, 1)), np.zeros(5, int))
    assert per[0]["at_bound"] and eta[0] == pytest.approx(grid[-1])


def test_materials_are_pooled_apart():
    """Two materials of a checker sample (other albedo, other η) get their own η; a texel
    that was not fitted takes its cluster's η and adds nothing to its sum."""
    grid = eta_candidates(16)
    t = np.log(grid - 1.0)
    labels_true = np.repeat([0, 1], 50)
    albedo = np.where(labels_true[:, None] == 0, [0.5, 0.2, 0.1], [0.1, 0.1, 0.6])
    ks = np.full((100, 3), 0.05)
    labels = material_clusters(np.log(np.column_stack([albedo, ks[:, :1]])), 2)
    assert len(set(labels[:50])) == 1 and len(set(labels[50:])) == 1 and labels[0] != labels[-1]
    centre = np.where(labels_true == 0, np.log(0.4), np.log(2.0))
    misfit = np.exp((t[None, :] - centre[:, None]) ** 2)
    usable = np.ones(100, bool)
    usable[0] = False
    misfit[0] = np.inf
    eta, _ = pooled_eta(grid, misfit, labels, usable)
    assert abs(eta[1] - 1.4) < 1e-6 and abs(eta[-1] - 3.0) < 1e-6 and eta[0] == eta[1]


def test_bounded_parameters_flag_every_change():
    ks = np.array([[0.5, 0.5, 0.5], [3.0, 0.2, 0.1], [np.nan, 0.1, 0.1], [0.1, 0.1, 0.1]])
    albedo = np.array([[0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [1.3, -0.1, 0.2]])
    eta = np.array([1.5, 20.0, 1.5, 1.2])
    ok = np.array([True, True, True, False])
    k, a, e, flags = bounded_parameters(ks, albedo, eta, ok, residual=np.array([0.01, 0.6, 0.01, 0.0]))
    assert np.all((k >= 0) & (k <= 1)) and np.all((a >= 0) & (a <= 1)) and np.all(np.isfinite(k))
    assert flags[0] == 0
    assert flags[1] == FIT_FLAGS["ks_bounded"] | FIT_FLAGS["eta_at_bound"] | FIT_FLAGS["poor_fit"]
    assert flags[2] == FIT_FLAGS["nonfinite"]
    assert flags[3] == FIT_FLAGS["no_fit"]
    assert flag_counts(flags)["ks_bounded"] == 1 and flag_counts(flags)["no_fit"] == 1


def test_median_eta_is_each_clusters_median_and_ignores_the_range_ends():
    """Each cluster takes the median of its usable texels' own η (in log(η − 1)): 30 % of
    the texels at the end of the range (20) or at 1.2 do not move it far from the 70 %
    near the truth, where a mean would; texels not usable do not count at all."""
    rng = np.random.default_rng(1)
    truth = np.array([1.5, 2.5])
    labels = np.repeat([0, 1], 100)
    eta = truth[labels] * np.exp(rng.normal(0.0, 0.03, 200))
    eta[rng.permutation(100)[:30]] = 20.0
    eta[100 + rng.permutation(100)[:30]] = 1.2
    usable = np.ones(200, bool)
    usable[:5] = False
    eta[:5] = 1000.0
    got, per = median_eta(eta, labels, usable)
    assert np.allclose(got[labels == 0], per[0]["eta"]) and np.allclose(got[labels == 1], per[1]["eta"])
    assert abs(per[0]["eta"] - 1.5) < 0.1 and abs(per[1]["eta"] - 2.5) < 0.15
    assert per[0]["texels"] == 100 and per[0]["estimates_25_75"][1] > 1.5
    mean = 1.0 + np.exp(np.log(eta[labels == 0][5:] - 1.0).mean())
    assert abs(mean - 1.5) > 0.3                          # what the median is robust against
