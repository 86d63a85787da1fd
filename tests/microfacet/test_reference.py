"""microfacet.reference: closed-form rendering of captures, ideal capture folders and the
default test geometry (docs/method.md §4-5)."""
from __future__ import annotations

import numpy as np
import pytest

from microfacet.capture import Manifest, radiance
from microfacet.procedural import tabulate_material
from microfacet.reference import (plane_hits, reference_images, test_manifest,
                                  write_reference_capture)


@pytest.fixture(scope="module")
def manifest():
    return test_manifest(texels=(6, 4), lights=(5, 4))


def test_test_manifest_geometry(manifest):
    cam = manifest.camera
    c = cam.position
    theta = np.degrees(np.arccos(c[2] / np.linalg.norm(c)))
    assert abs(theta - 45.0) < 1e-6                      # oblique camera, docs/method.md §4
    corners = np.array([[x, y, 0.0] for x in (-0.005, 0.005) for y in (-0.005, 0.005)])
    px = cam.project(corners)
    assert np.all(px >= 0) and np.all(px[:, 0] <= cam.width) and np.all(px[:, 1] <= cam.height)
    lights = np.stack([im.light_position for im in manifest.images])
    assert len(lights) == 20 and np.allclose(lights[:, 2], 0.04)
    # The mirror direction of the sample centre (y = +height for 45°) is inside the grid.
    assert lights[:, 1].min() < 0.04 < lights[:, 1].max()


def test_lambertian_images_match_closed_form(manifest):
    """k_s = 0: every pixel is a_d/π · L (n·i) / r² · exposure at the ray's hit point,
    independent of the BRDF code; pixels off the sample are 0."""
    albedo = np.array([0.5, 0.25, 0.125])
    mat = tabulate_material("ggx", 0.3, ks=0.0, albedo=albedo, texels=(6, 4))
    for im in manifest.images:
        im.exposure_s = 0.5
    imgs = reference_images(manifest, mat)
    pix, x, _, _ = plane_hits(manifest)
    q = 7
    im = manifest.images[q]
    d = im.light_position - x
    r2 = np.sum(d * d, 1)
    expected = albedo / np.pi * im.intensity * (d[:, 2] / np.sqrt(r2) / r2)[:, None] * 0.5
    flat = imgs[q].reshape(-1, 3)
    np.testing.assert_allclose(flat[pix], expected, rtol=1e-5)
    off = np.ones(len(flat), bool)
    off[pix] = False
    assert off.any() and np.all(flat[off] == 0)


def test_reference_capture_folder_round_trip(tmp_path, manifest):
    mat = tabulate_material("ggx", 0.2, ks=0.1, albedo=(0.3, 0.3, 0.3), texels=(6, 4))
    clean = reference_images(manifest, mat)
    write_reference_capture(tmp_path / "cap", manifest, mat, noise=0.05, seed=3)
    m2 = Manifest.load(tmp_path / "cap")
    assert len(m2.images) == len(manifest.images)
    noisy = np.stack([radiance(tmp_path / "cap", im) * im.exposure_s for im in m2.images])
    lit = clean > 1e-3 * clean.max()
    rel = noisy[lit] / clean[lit] - 1.0
    assert abs(rel.mean()) < 0.01 and abs(rel.std() - 0.05) < 0.005   # the documented noise model


def test_saturation_clips(tmp_path):
    m = test_manifest(texels=(4, 4), lights=(3, 3))
    mat = tabulate_material("ggx", 0.2, ks=0.5, albedo=(0.3, 0.3, 0.3), texels=(4, 4))
    sat = float(0.5 * reference_images(m, mat).max())
    m.camera.saturation = sat
    write_reference_capture(tmp_path / "cap", m, mat)
    m2 = Manifest.load(tmp_path / "cap")
    vals = np.stack([radiance(tmp_path / "cap", im) for im in m2.images])
    assert vals.max() == pytest.approx(sat, rel=1e-6)


def _two_camera_manifest(lights=(4, 3), second_size=None):
    """The test geometry seen by two cameras: the default 45° one and a steeper one at
    another azimuth (its own image size), every light by both, images interleaved."""
    from microfacet.capture import CaptureImage

    a = test_manifest(texels=(6, 4), lights=lights)
    b = test_manifest(texels=(6, 4), lights=lights, camera_theta_deg=20.0, camera_phi_deg=30.0,
                      image_size=second_size)
    b.camera.name = "steep"
    images = []
    for ia, ib in zip(a.images, b.images):
        images.append(ia)
        images.append(CaptureImage(ib.file.replace(".exr", "_c1.exr"), ib.led, ib.gantry_mm,
                                   ib.light_position, ib.intensity, 0.5, camera=1))
    return Manifest(cameras=[a.camera, b.camera], sample=a.sample, images=images)


def test_two_camera_reference_is_each_cameras_own_reference(tmp_path):
    """Each image of a two-camera manifest is rendered from its own camera, at its size:
    image by image, bit for bit, the one-camera reference of ``for_camera(k)``; the
    capture folder clips each camera at its own saturation."""
    from microfacet.reference import image_chunks, material_brdf_fn, radiance_chunks

    two = _two_camera_manifest()
    a, b = two.cameras
    assert (b.width, b.height) != (a.width, a.height)
    mat = tabulate_material("ggx", 0.2, 0.4, ks=0.5, albedo=(0.3, 0.2, 0.1), texels=(6, 4))
    imgs = reference_images(two, mat, chunk_pixels=3000)
    assert isinstance(imgs, list) and len(imgs) == len(two.images)
    for k in (0, 1):
        one = two.for_camera(k)
        ref = reference_images(one, mat, chunk_pixels=3000)
        mine = [img for im, img in zip(two.images, imgs) if im.camera == k]
        assert len(mine) == len(one.images) == 12
        for r, m in zip(ref, mine):
            assert m.shape == (two.cameras[k].height, two.cameras[k].width, 3)
            np.testing.assert_array_equal(m, r)
        for got, want in zip(plane_hits(two, k), plane_hits(one)):
            np.testing.assert_array_equal(got, want)
    # Every chunk holds one camera's images, at its size; texel-space radiance too.
    fn = material_brdf_fn(mat)
    for ims, v in image_chunks(two, fn, 3000):
        cam = two.cameras[ims[0].camera]
        assert len({im.camera for im in ims}) == 1 and v.shape[1:3] == (cam.height, cam.width)
    x = two.sample.texel_positions().reshape(-1, 3)
    rows, cols = np.divmod(np.arange(24), 6)
    chunks = [{im.camera for im in ims} for ims, _ in radiance_chunks(two, x, rows, cols, fn, 100)]
    assert all(len(c) == 1 for c in chunks) and set().union(*chunks) == {0, 1}
    # Same-size cameras give one array; the capture folder clips each camera at its own level.
    same = _two_camera_manifest(second_size=(two.camera.width, two.camera.height))
    stack = reference_images(same, mat)
    assert isinstance(stack, np.ndarray) and stack.shape[0] == len(same.images)
    sat = float(0.5 * max(img.max() for im, img in zip(two.images, imgs) if im.camera == 1))
    two.cameras[1].saturation = sat
    write_reference_capture(tmp_path / "cap", two, mat)
    m2 = Manifest.load(tmp_path / "cap")
    assert m2.n_cameras == 2 and m2.cameras[1].name == "steep"
    for im, img in zip(m2.images, imgs):
        got = radiance(tmp_path / "cap", im) * im.exposure_s
        np.testing.assert_array_equal(got, img if im.camera == 0 else np.minimum(img, sat))
