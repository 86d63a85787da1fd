"""fitter.sample_cache: every image read once; each chunk's samples those of extract_samples."""
from __future__ import annotations

import numpy as np
import pytest

import fitter.sample_cache as sample_cache
from fitter.sample_cache import REPORT, cached_samples, write_sample_cache
from fitter.samples import extract_samples, summarize_exclusions
from capture_util import two_camera_manifest
from microfacet.capture import Manifest
from microfacet.errors import FormatError
from microfacet.exr import read_channel, write_exr
from microfacet.procedural import tabulate_material
from microfacet.reference import write_reference_capture

TEXELS = (6, 5)
LEDS = {"count": 8, "pitch_mm": 5.0, "bar_width_mm": 3.0, "bar_thickness_mm": 2.0, "bar_margin_mm": 5.0}


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Two cameras (45° and 15° from the normal, the steep one behind the LED bar for some
    lights), one image missing, half of another NaN, and camera 0 saturating."""
    folder = tmp_path_factory.mktemp("two_cameras")
    m = two_camera_manifest(TEXELS, (21, 2), rig={"leds": LEDS})
    mat = tabulate_material("ggx", 0.2, 0.3, rotation_deg=20, eta=1.5, ks=0.2, albedo=(0.4, 0.3, 0.2),
                            texels=TEXELS, pattern="concentric")
    for k in (0, 1):
        write_reference_capture(folder, m.for_camera(k), mat)
    (folder / m.images[3].file).unlink()
    f = folder / m.images[8].file
    img = read_channel(f, "RGB").copy()
    img[:, : img.shape[1] // 2] = np.nan
    write_exr(f, {"RGB": img})
    m.cameras[0].saturation = 0.5 * float(max(np.nanmax(read_channel(folder / im.file, "RGB"))
                                              for im in m.images if im.camera == 0 and (folder / im.file).is_file()))
    m.save(folder)
    return folder, Manifest.load(folder)


def test_chunks_from_the_cache_are_the_samples_of_the_images(capture, tmp_path):
    folder, m = capture
    report = write_sample_cache(folder, m, tmp_path / "cache")
    whole = extract_samples(folder, m)
    for key in ("missing", "corrupt", "nonfinite", "saturated", "occluded", "outside"):
        assert report[key] == whole.exclusions[key], key
    assert report["missing"] and report["nonfinite"] and report["saturated"] and report["occluded"]
    for texels in (slice(0, 7), slice(7, 30), slice(29, 30)):
        got, want = cached_samples(tmp_path / "cache", m, texels), extract_samples(folder, m, texels=texels)
        for name in ("rows", "cols", "wi", "wo", "valid", "camera"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        # ρ as extract_samples computes it, rounded to float32 by the cache
        np.testing.assert_array_equal(got.rho, want.rho.astype(np.float32).astype(np.float64))
        assert summarize_exclusions(got.exclusions) == []           # the cache's report is the capture's


def test_a_complete_cache_is_reused_and_an_unusable_capture_is_an_error(capture, tmp_path, monkeypatch):
    folder, m = capture
    first = write_sample_cache(folder, m, tmp_path / "cache")
    assert (tmp_path / "cache" / REPORT).is_file() and not list((tmp_path / "cache").glob("*.tmp*"))

    def boom(*a, **k):
        raise AssertionError("an image read again")
    monkeypatch.setattr(sample_cache, "image_radiance", boom)
    assert write_sample_cache(folder, m, tmp_path / "cache") == first
    monkeypatch.undo()
    with pytest.raises(FormatError, match=m.images[3].file):
        write_sample_cache(folder, m, tmp_path / "strict", strict=True)
    assert not (tmp_path / "strict" / REPORT).exists()          # no cache that looks complete
