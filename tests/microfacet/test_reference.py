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
