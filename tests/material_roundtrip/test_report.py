"""The report's metrics, NDF analysis, pictures and page (material_roundtrip.metrics, .figures, .report)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from material_roundtrip import figures, metrics, report
from microfacet.analytic import make_ndf
from microfacet.grid import DEFAULT_GRID
from microfacet.procedural import tabulate_material


def test_psnr_and_relative_rmse(rng):
    ref = rng.random((32, 32, 3))
    assert metrics.psnr(ref, ref) == float("inf")
    sigma = 0.01
    noisy = ref + sigma * rng.standard_normal(ref.shape)
    expected = 20 * np.log10(ref.max() / sigma)
    assert abs(metrics.psnr(ref, noisy) - expected) < 0.3     # sampling error of the MSE: ~0.1 dB
    assert abs(metrics.relative_rmse(ref, noisy) - sigma / np.sqrt(np.mean(ref ** 2))) < 1e-3
    # the mask keeps the comparison to the object's pixels
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    bad = noisy.copy()
    bad[~mask] += 1.0
    assert abs(metrics.psnr(ref, bad, mask=mask) - metrics.psnr(ref[mask], noisy[mask])) < 1e-9
    assert metrics.psnr(ref, bad) < metrics.psnr(ref, bad, mask=mask) - 20


def test_ssim_orders_by_degradation(rng):
    x = np.linspace(0, 1, 48)
    ref = np.stack([np.outer(x, x)] * 3, -1) * 0.8
    small = ref + 0.01 * rng.standard_normal(ref.shape)
    large = ref + 0.1 * rng.standard_normal(ref.shape)
    s_ref, s_small, s_large = (metrics.ssim(ref, t) for t in (ref, small, large))
    assert s_ref == pytest.approx(1.0)
    assert s_ref > s_small > s_large
    assert metrics.ssim(ref[:5, :5], ref[:5, :5]) is None


def test_stack_metrics_average_per_image():
    ref = np.ones((3, 8, 8, 3))
    test = ref.copy()
    test[0] += 0.1      # 20 dB
    test[1] += 0.01     # 40 dB
    m = metrics.stack_metrics(ref, test)
    assert m["images"] == 3
    assert m["psnr"] == pytest.approx(30.0)        # image 2 is exact (∞) and left out of the mean
    assert m["psnr_min"] == pytest.approx(20.0)


def test_anisotropy_direction_of_rotated_ggx():
    """The widest spread of a GGX with α_u < α_v lies along v, turned with the NDF."""
    g = DEFAULT_GRID
    base = g.tabulate(make_ndf("ggx", 0.1, 0.4))
    for deg in (0.0, 30.0, 100.0):
        angle, strength = metrics.anisotropy(g, g.rotate(base, np.radians(deg)))
        expect = np.mod(np.radians(deg) + np.pi / 2, np.pi)
        d = abs(angle - expect)
        assert np.degrees(min(d, np.pi - d)) < 1.0
        assert strength > 0.8
    _, iso = metrics.anisotropy(g, g.tabulate(make_ndf("ggx", 0.3, 0.3)))
    assert iso < 0.02
    mat = tabulate_material("ggx", 0.1, 0.4, texels=(4, 4), pattern="checker", squares=2)
    a, s = metrics.material_anisotropy(mat)
    assert a.shape == (4, 4)
    d = np.abs(a - np.mod(mat.rotation + np.pi / 2, np.pi))
    assert np.degrees(np.minimum(d, np.pi - d)).max() < 1.0


def test_ndf_relative_l2():
    g = DEFAULT_GRID
    d = g.tabulate(make_ndf("ggx", 0.2, 0.3))
    assert metrics.ndf_relative_l2(g, d, d) == pytest.approx(0.0)
    assert metrics.ndf_relative_l2(g, 1.1 * d, d) == pytest.approx(0.1)
    mask = np.zeros(g.shape, bool)
    mask[:4] = True
    wrong = d.copy()
    wrong[10:] = 0.0
    assert metrics.ndf_relative_l2(g, wrong, d, mask) == pytest.approx(0.0)
    assert metrics.ndf_relative_l2(g, wrong, d, ~mask) > 0.1


def test_figures_html_and_json(tmp_path, rng):
    """Every picture is a real PNG; the page lists them with their captions; the JSON
    holds the numbers (infinities as strings)."""
    import matplotlib.image as mpimg

    ref = rng.random((16, 16, 3))
    imgs = {"ground truth": ref, "a": ref * 1.1, "b": ref + 0.2}
    per = {n: metrics.image_metrics(ref, v) for n, v in imgs.items() if n != "ground truth"}
    f1 = figures.comparison_figure(tmp_path / "cmp.png", imgs, "ground truth", "t", per)
    g = DEFAULT_GRID
    t = g.tabulate(make_ndf("satin2", 0.3, 0.12))
    un = np.zeros(g.shape, bool)
    un[:, :40] = True
    f2 = figures.ndf_figure(tmp_path / "ndf.png", g, [("texel (0, 0)", {"gt": (t, None), "partial": (t, un)})], "n")
    mat = tabulate_material("satin2", 0.3, 0.12, texels=(4, 4), pattern="checker", squares=2)
    f3 = figures.maps_figure(tmp_path / "maps.png", {"gt": mat}, "m")
    f4 = figures.psnr_bar_figure(tmp_path / "bar.png", {"x": {"a": 30.0, "b": float("inf")}}, "p")
    for f in (f1, f2, f3, f4):
        img = mpimg.imread(f)
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.05       # not blank
    page = report.write_html(tmp_path, "T", [("S", report.html_table({"a": per["a"]}, ["psnr"]),
                                           [(f1, "caption one"), (f2, "caption two")])])
    text = page.read_text()
    assert 'src="cmp.png"' in text and "caption two" in text and "<table>" in text
    report.write_json(tmp_path / "r.json", {"x": float("inf"), "y": np.float32(2.5), "z": np.arange(2)})
    assert json.loads((tmp_path / "r.json").read_text()) == {"x": "inf", "y": 2.5, "z": [0, 1]}
