"""The simulated camera against the closed form of docs/method.md §5.1 (issue 3, test 1),
and no kernel recompilation when the light moves."""
from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from microfacet.material import Material
from microfacet.procedural import tabulate_material
from microfacet.reference import plane_hits, reference_images
from rig.capture import run_capture
from rig.config import RigConfig
from rig.camera import SimulatedCamera
from rig_util import small_rig, urls


def interior(manifest, margin_texel=0.02, margin_sample=0.03):
    """Flat indices of pixels whose centre ray lands well inside a texel and the sample."""
    pix, x, _, _ = plane_hits(manifest)
    w, h = manifest.sample.texels
    u = (x[:, 0] / manifest.sample.size[0] + 0.5)
    v = (x[:, 1] / manifest.sample.size[1] + 0.5)
    fu, fv = u * w - np.floor(u * w), v * h - np.floor(v * h)
    keep = (np.minimum(fu, 1 - fu) > margin_texel) & (np.minimum(fv, 1 - fv) > margin_texel)
    keep &= (np.minimum(u, 1 - u) > margin_sample) & (np.minimum(v, 1 - v) > margin_sample)
    return pix[keep]


def captured(folder, manifest):
    from microfacet.capture import radiance
    return np.stack([radiance(folder, im) * im.exposure_s for im in manifest.images])


def relative_error(sim, ref, pix):
    s = sim.reshape(len(sim), -1, 3)[:, pix]
    r = ref.reshape(len(ref), -1, 3)[:, pix]
    assert np.all(r > 0)
    return np.abs(s - r) / r


def test_lambertian_matches_closed_form(tmp_path):
    rig = small_rig(tmp_path)
    g, led = urls()
    m = run_capture(tmp_path / "cap", "diffuse:0.5", rig, g, led, progress=False)
    assert len(m.images) == 18
    mat = tabulate_material(ks=0.0, albedo=(0.5, 0.5, 0.5), texels=m.sample.texels)
    ref = reference_images(m, mat)
    sim = captured(tmp_path / "cap", m)
    pix = interior(m)
    assert len(pix) > 0.5 * m.camera.width * m.camera.height * 0.3
    err = relative_error(sim, ref, pix)
    assert err.max() < 0.01, err.max()
    # Light falls off with distance: the images really differ from light to light.
    assert np.std([img.mean() for img in sim]) > 0.05 * np.mean([img.mean() for img in sim])


def test_tabulated_ggx_matches_closed_form(tmp_path):
    mat = tabulate_material("ggx", alpha_u=0.15, alpha_v=0.35, rotation_deg=20.0, eta=1.5,
                            ks=(0.6, 0.5, 0.4), albedo=(0.1, 0.15, 0.2), texels=(8, 8),
                            pattern="checker", squares=2)
    mat.save(tmp_path / "ggx")
    rig = small_rig(tmp_path, gantry={"start_mm": 60.0, "stop_mm": 110.0, "step_mm": 25.0},
                    leds={"count": 6, "pitch_mm": 8.0})
    g, led = urls()
    m = run_capture(tmp_path / "cap", tmp_path / "ggx", rig, g, led, progress=False)
    ref = reference_images(m, Material.load(tmp_path / "ggx"))
    sim = captured(tmp_path / "cap", m)
    pix = interior(m)
    err = relative_error(sim, ref, pix)
    assert err.max() < 0.01, err.max()
    # The specular lobe is in view: some pixels are far brighter than the diffuse floor.
    assert ref.max() > 5 * np.median(ref[ref > 0])


def test_moving_the_light_does_not_recompile(tmp_path):
    rig = RigConfig.load(small_rig(tmp_path))
    cam = SimulatedCamera(rig, "diffuse:0.8")
    cam.radiance([0.0, 0.0, 0.04], [0.01] * 3)           # compile once
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()                                   # clear
    try:
        a = cam.radiance([0.02, -0.01, 0.04], [0.02, 0.01, 0.01])
        b = cam.radiance([-0.03, 0.02, 0.04], [0.01, 0.01, 0.03])
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in hist if k["type"] == dr.KernelType.JIT]
    assert len(jit) >= 2
    assert all(k["cache_hit"] for k in jit), [k.get("cache_hit") for k in jit]
    assert not np.allclose(a, b)


def test_material_specs(tmp_path):
    from microfacet.errors import FormatError
    from rig.scene import bsdf_spec
    assert bsdf_spec("diffuse:0.2,0.3,0.4")["reflectance"]["value"] == [0.2, 0.3, 0.4]
    assert bsdf_spec("roughconductor:0.1")["alpha"] == 0.1
    (tmp_path / "b.json").write_text('{"type": "roughplastic", "alpha": 0.2}')
    assert bsdf_spec(tmp_path / "b.json")["type"] == "roughplastic"
    (tmp_path / "b.xml").write_text('<bsdf version="3.0.0" type="diffuse"/>')
    import mitsuba as mi
    assert isinstance(bsdf_spec(tmp_path / "b.xml")["object"], mi.BSDF)
    (tmp_path / "s.xml").write_text('<shape version="3.0.0" type="sphere"/>')
    for spec, msg in [(tmp_path / "nope", "material not found"),
                      (tmp_path / "s.xml", "not a BSDF"),
                      ("diffuse:2", r"in \[0, 1\]"),
                      (tmp_path, "not a material folder")]:
        with pytest.raises(FormatError, match=msg):
            bsdf_spec(spec)
    (tmp_path / "bad.json").write_text("[1]")
    with pytest.raises(FormatError, match="bad.json: expected a Mitsuba BSDF"):
        bsdf_spec(tmp_path / "bad.json")


def test_measured_rgl_material_captures(tmp_path):
    from conftest import shared_data
    bsdf = shared_data("rgl", "vch_golden_yellow_rgb.bsdf")
    rig = small_rig(tmp_path, gantry={"start_mm": 60.0, "stop_mm": 100.0, "step_mm": 40.0})
    g, led = urls()
    m = run_capture(tmp_path / "cap", bsdf, rig, g, led, progress=False)
    sim = captured(tmp_path / "cap", m)
    pix = interior(m)
    vals = sim.reshape(len(sim), -1, 3)[:, pix]
    assert np.all(np.isfinite(vals)) and np.all(vals >= 0) and np.mean(vals > 0) > 0.9
    # A glossy golden-yellow film: red/green above blue, and a highlight well above the rest.
    assert vals[..., 0].mean() > vals[..., 2].mean()
    assert vals.max() > 3 * np.median(vals)


def test_simulate_capture_of_a_given_manifest(tmp_path):
    """rig.simulate renders any manifest (the fitter's round trip uses it)."""
    from microfacet.capture import Manifest
    from microfacet.reference import test_manifest
    from rig.simulate import simulate_capture
    m = test_manifest(texels=(4, 4), lights=(3, 2))
    mat = tabulate_material("ggx", alpha_u=0.3, ks=0.3, albedo=(0.2, 0.3, 0.4), texels=(4, 4))
    mat.save(tmp_path / "mat")
    simulate_capture(tmp_path / "cap", m, {"type": "tabulated_microfacet",
                                           "filename": str(tmp_path / "mat")}, progress=False)
    m2 = Manifest.load(tmp_path / "cap")
    err = relative_error(captured(tmp_path / "cap", m2), reference_images(m2, mat), interior(m2))
    assert err.max() < 0.01
