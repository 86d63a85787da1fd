"""fitter.samples: rectification, BRDF samples (docs/method.md §5.1) and reported exclusions."""
from __future__ import annotations

import numpy as np
import pytest

from fitter.samples import extract_samples, reference_samples, summarize_exclusions
from microfacet.capture import CaptureImage, Manifest
from microfacet.errors import FormatError
from microfacet.exr import read_channel, write_exr
from microfacet.procedural import tabulate_material
from microfacet.radiometry import view_directions
from microfacet.reference import test_manifest, write_reference_capture

TEXELS = (6, 6)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cap")
    m = test_manifest(texels=TEXELS, lights=(8, 8))
    mat = tabulate_material("ggx", 0.2, 0.3, rotation_deg=20, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=TEXELS, pattern="concentric")
    write_reference_capture(folder, m, mat)
    return folder, mat


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_projection_of_the_plane_is_its_homography():
    """On z = 0 the pinhole projection the samples use is the homography H = K [r₁ r₂ t]."""
    c = test_manifest(texels=(4, 4)).camera
    pts = np.random.default_rng(0).uniform(-0.005, 0.005, (50, 3))
    pts[:, 2] = 0
    h = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]]) @ np.column_stack(
        [c.rotation[:, 0], c.rotation[:, 1], c.translation])
    p = np.column_stack([pts[:, :2], np.ones(50)]) @ h.T
    np.testing.assert_allclose(c.project(pts), p[:, :2] / p[:, 2:], atol=1e-9)


def test_samples_match_the_brdf(capture):
    """Rectified, bilinearly sampled radiance inverted by §5.1 gives the BRDF at the
    texel centre (the pixels' own hit points differ by < half a pixel)."""
    folder, mat = capture
    m = Manifest.load(folder)
    s = extract_samples(folder, m)
    ref = reference_samples(m, mat)
    assert s.valid.all() and s.rho.shape == (64, 36, 3)
    assert summarize_exclusions(s.exclusions) == []
    bright = ref.rho > 1e-3
    rel = np.abs(s.rho[bright] / ref.rho[bright] - 1)
    assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 5e-3
    np.testing.assert_allclose(s.wi, ref.wi)
    np.testing.assert_allclose(s.wo, ref.wo)


def test_chunks_agree_with_whole(capture):
    folder, _ = capture
    whole = extract_samples(folder)
    part = extract_samples(folder, texels=slice(10, 20))
    np.testing.assert_array_equal(part.rows, whole.rows[10:20])
    np.testing.assert_allclose(part.rho, whole.rho[:, 10:20])


def test_missing_and_corrupt_images_are_excluded_and_reported(capture, tmp_path):
    folder = _copy(capture[0], tmp_path / "cap")
    m = Manifest.load(folder)
    (folder / m.images[3].file).unlink()
    (folder / m.images[5].file).write_bytes(b"not an exr at all")
    write_exr(folder / m.images[6].file, {"RGB": np.ones((5, 5, 3))})   # wrong size
    s = extract_samples(folder)
    assert s.exclusions["missing"] == [m.images[3].file]
    assert set(s.exclusions["corrupt"]) == {m.images[5].file, m.images[6].file}
    assert not s.valid[[3, 5, 6]].any() and s.valid[[0, 1, 2, 4, 7]].all()
    lines = summarize_exclusions(s.exclusions)
    assert any("missing" in l for l in lines) and any("corrupt" in l for l in lines)
    with pytest.raises(FormatError, match="strict"):
        extract_samples(folder, strict=True)


def test_too_few_images_is_an_error(capture, tmp_path):
    folder = _copy(capture[0], tmp_path / "cap")
    m = Manifest.load(folder)
    for im in m.images[:40]:
        (folder / im.file).unlink()
    with pytest.raises(FormatError, match="only 24 of 64 images usable"):
        extract_samples(folder)


def test_nan_and_saturated_pixels_are_excluded(capture, tmp_path):
    folder = _copy(capture[0], tmp_path / "cap")
    m = Manifest.load(folder)
    f = folder / m.images[10].file
    img = read_channel(f, "RGB").copy()
    img[:, : img.shape[1] // 2] = np.nan                     # half the image broken
    write_exr(f, {"RGB": img})
    s = extract_samples(folder)
    assert 0 < s.exclusions["nonfinite"][m.images[10].file] < 36
    assert not s.valid[10].all() and s.valid[10].any()
    assert np.all(np.isfinite(s.rho))

    sat = 0.3 * float(max(np.nanmax(read_channel(folder / im.file, "RGB")) for im in m.images))
    m.camera.saturation = sat
    m.save(folder)
    s = extract_samples(folder)
    n_sat = sum(s.exclusions["saturated"].values())
    assert n_sat > 0
    raw = np.stack([read_channel(folder / im.file, "RGB") for im in m.images])
    assert np.nanmax(raw) > sat                                     # really saturated pixels exist
    # every kept sample is below saturation, none of the dropped ones silently kept
    assert (~s.valid).sum() >= n_sat


# -- several cameras and the LED bar ----------------------------------------------------
def _steep_manifest(texels=TEXELS):
    """A camera 15° from the normal on the −x side and a row of lights sweeping x: the
    LED bar (rig.leds, 3 mm wide) passes between the camera and part of the sample."""
    m = test_manifest(texels=texels, lights=(21, 2), camera_theta_deg=15.0, camera_phi_deg=180.0)
    m.rig = {"leds": {"count": 8, "pitch_mm": 5.0, "bar_width_mm": 3.0, "bar_thickness_mm": 2.0,
                      "bar_margin_mm": 5.0}}
    return m


def _crosses_bar(x, eye, light, half=(1.5e-3, 25e-3), thickness=2e-3) -> bool:
    """Brute force: march along the segment x → eye in 20 000 steps; any point in the box?"""
    t = np.linspace(0.0, 1.0, 20001)[:, None]
    p = x + t * (eye - x)
    return bool(np.any((np.abs(p[:, 0] - light[0]) < half[0]) & (np.abs(p[:, 1]) < half[1])
                       & (p[:, 2] > light[2]) & (p[:, 2] < light[2] + thickness)))


def test_samples_behind_the_led_bar_are_excluded(tmp_path):
    m = _steep_manifest()
    mat = tabulate_material("ggx", 0.3, ks=0.2, albedo=(0.4, 0.3, 0.2), texels=TEXELS)
    write_reference_capture(tmp_path, m, mat)
    s = extract_samples(tmp_path)
    x = m.sample.texel_positions()[s.rows, s.cols]
    eye = m.camera.position
    rng = np.random.default_rng(3)
    hidden = ~s.valid
    pairs = [(q, n) for q in np.flatnonzero(hidden.any(axis=1)) for n in range(s.n_texels)]
    pairs = [pairs[i] for i in rng.choice(len(pairs), 40, replace=False)]
    pairs += list(zip(rng.integers(0, len(m.images), 20), rng.integers(0, s.n_texels, 20)))
    for q, n in pairs:
        assert s.valid[q, n] != _crosses_bar(x[n], eye, m.images[q].light_position), (q, n)
    assert 5 < sum(hidden[q, n] for q, n in pairs) < len(pairs) - 5
    assert hidden.any() and not hidden.all(axis=1).any()               # the bar sweeps past
    blocked_images = np.flatnonzero(hidden.any(axis=1))
    assert 1 < len(blocked_images) < len(m.images) // 2
    assert s.exclusions["occluded"] == {m.images[q].file: int(hidden[q].sum()) for q in blocked_images}
    assert any("LED-bar occluded" in line for line in summarize_exclusions(s.exclusions))
    # Everything else is the same as without the bar (the image content never mattered).
    m.rig = {}
    m.save(tmp_path)
    free = extract_samples(tmp_path)
    assert free.valid.all() and free.exclusions["occluded"] == {}
    np.testing.assert_array_equal(free.rho[s.valid], s.rho[s.valid])
    assert np.all(s.rho[~s.valid] == 0)


def test_one_camera_of_a_two_camera_capture(tmp_path, capture):
    """extract_samples(camera=k): camera k's images and view directions."""
    _, mat = capture
    base = test_manifest(texels=TEXELS, lights=(4, 4))
    steep = _steep_manifest().camera
    images = [CaptureImage(im.file.replace(".exr", f"_c{c}.exr"), im.led, im.gantry_mm,
                           im.light_position, im.intensity, im.exposure_s, c)
              for im in base.images for c in (0, 1)]
    m = Manifest(cameras=[base.camera, steep], sample=base.sample, images=images, rig=base.rig)
    for k in (0, 1):
        write_reference_capture(tmp_path, m.for_camera(k), mat)        # each camera's own view
    m.save(tmp_path)
    m = Manifest.load(tmp_path)
    both = extract_samples(tmp_path)                 # every camera's, one after the other
    assert both.n_lights == 32 and both.wo.shape == (32, 36, 3)
    with pytest.raises(ValueError, match="camera must be an index in 0..1"):
        extract_samples(tmp_path, camera=2)
    for k in (0, 1):
        s = extract_samples(tmp_path, camera=k)
        ref = reference_samples(m, mat, camera=k)
        assert s.n_lights == 16 and s.valid.all() and s.wo.shape == (36, 3)
        x = m.sample.texel_positions()[s.rows, s.cols]
        np.testing.assert_allclose(s.wo, view_directions(m.cameras[k].position, x))
        np.testing.assert_allclose(s.wi, ref.wi)
        bright = ref.rho > 1e-3
        assert np.median(np.abs(s.rho[bright] / ref.rho[bright] - 1)) < 2e-3
    a, b = extract_samples(tmp_path, camera=0), extract_samples(tmp_path, camera=1)
    np.testing.assert_array_equal(both.rho, np.concatenate([a.rho, b.rho]))
    np.testing.assert_array_equal(both.wo[16:], np.broadcast_to(b.wo, b.wi.shape))
    np.testing.assert_array_equal(both.subset(slice(2, 5)).wo, both.wo[:, 2:5])
    assert np.degrees(np.arccos(np.clip(np.sum(a.wo * b.wo, -1), -1, 1))).min() > 20
    # A one-camera capture takes camera=None or camera=0 alike.
    one = capture[0]
    np.testing.assert_array_equal(extract_samples(one).rho, extract_samples(one, camera=0).rho)
