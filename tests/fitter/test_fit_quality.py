"""A capture the model cannot explain gets flags and a sane material, not garbage
(fitter.quality, the fit's residual)."""
from __future__ import annotations

import numpy as np

from fitter.pipeline import fit_capture
from microfacet import analytic, ops
from microfacet.material import FIT_FLAGS, POOR_FIT, Material
from microfacet.reference import test_manifest, write_reference_capture


def _sharp_coating(alpha=0.004, eta=1.5, albedo=(0.3, 0.1, 0.05)):
    """A clear coat far sharper than the 32 × 96 grid can hold (its peak is narrower than
    the bins near the pole) over a red base: Smith GGX with the true Fresnel term."""
    def brdf(rows, cols, wi, wo):
        wo = np.broadcast_to(wo, wi.shape)
        h = wi + wo
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        g = 1.0 / ((1.0 + analytic.ggx_lambda(wi, alpha, alpha)) * (1.0 + analytic.ggx_lambda(wo, alpha, alpha)))
        fr = ops.fresnel_dielectric(ops.NP, np.sum(wi * h, -1), eta)
        cos = np.maximum(wi[..., 2], 1e-6) * np.maximum(wo[..., 2], 1e-6)
        spec = np.where((wi[..., 2] > 0) & (wo[..., 2] > 0), fr * analytic.ggx(h, alpha, alpha) * g / (4 * cos), 0.0)
        return np.asarray(albedo) / np.pi + spec[..., None]
    return brdf


def test_a_coating_sharper_than_the_grid_gets_flags_and_a_physical_material(tmp_path):
    capture = write_reference_capture(tmp_path / "cap", test_manifest(texels=(8, 8), lights=(16, 16)),
                                      brdf_fn=_sharp_coating(), provenance={"source": "test"})
    r = fit_capture(capture, tmp_path / "fit", synthesis=False, progress=False)
    mat = Material.load(tmp_path / "fit")
    for a in (mat.ks, mat.albedo, mat.eta, mat.ndf, mat.fit_residual):
        assert np.all(np.isfinite(a))
    assert np.all((mat.ks >= 0) & (mat.ks <= 1)) and np.all((mat.albedo >= 0) & (mat.albedo <= 1))
    assert np.abs(mat.albedo.mean((0, 1)) - [0.3, 0.1, 0.05]).max() < 0.05     # the base is still right
    counts = r.material.provenance["fit_flags"]
    assert counts["ks_bounded"] + counts["poor_fit"] > 0, counts                # and it says what it missed
    poor = (mat.fit_flags & FIT_FLAGS["poor_fit"]) > 0                        # the map agrees
    assert np.array_equal(poor, mat.fit_residual > POOR_FIT) and poor.sum() == counts["poor_fit"]
    assert np.count_nonzero(mat.fit_flags & FIT_FLAGS["ks_bounded"]) == counts["ks_bounded"]
