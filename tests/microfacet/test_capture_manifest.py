"""The capture manifest with several cameras (version 2) and the version 1 it still reads."""
from __future__ import annotations

import json

import numpy as np
import pytest

from microfacet.capture import Camera, CaptureImage, Manifest, Sample
from microfacet.errors import FormatError
from microfacet.reference import test_manifest


def _two_camera_manifest() -> Manifest:
    m = test_manifest(texels=(4, 4), lights=(3, 2))
    steep = Camera.look_at([0.0, -0.05, 0.19], [0, 0, 0], [0, 0, 1], 20.0, 40, 30, name="steep")
    images = [CaptureImage(im.file.replace(".exr", f"_c{c}.exr"), im.led, im.gantry_mm,
                           im.light_position, im.intensity, im.exposure_s, c)
              for im in m.images for c in (0, 1)]
    return Manifest(cameras=[m.camera, steep], sample=m.sample, images=images, rig=m.rig)


# An older build's manifest.json, as it wrote it (version 1, one camera, no camera fields).
V1 = {"format": "microfacet-capture", "version": 1,
      "camera": {"width": 8, "height": 6, "fx": 10.0, "fy": 10.0, "cx": 4.0, "cy": 3.0,
                 "rotation": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "translation": [0, 0, 0.2],
                 "saturation": None},
      "sample": {"size": [0.01, 0.01], "texels": [2, 2]},
      "images": [{"file": "a.exr", "led": 0, "gantry_mm": 1.0, "light_position": [0, 0, 0.04],
                  "intensity": [0.01, 0.01, 0.01], "exposure_s": 1.0}],
      "calibration": {}, "rig": {}, "provenance": {}}


def test_version_1_manifest_still_loads(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps(V1))
    m = Manifest.load(tmp_path)
    assert m.n_cameras == 1 and m.cameras == [m.camera] and m.camera.width == 8
    assert m.images[0].camera == 0 and m.camera.name == ""
    # Written back unchanged: one unnamed camera stays version 1, byte for byte the old layout.
    assert m.to_json() == V1
    m.save(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text()) == V1


def test_single_camera_code_keeps_working():
    m = test_manifest(texels=(4, 4), lights=(2, 2))
    assert m.camera is m.cameras[0] and m.n_cameras == 1
    other = Camera.look_at([0.0, 0.1, 0.2], [0, 0, 0], [0, 0, 1], 30.0, 16, 12)
    m.camera = other                                     # the setter replaces the primary
    assert m.cameras == [other]
    m.camera.saturation = 5.0
    assert m.cameras[0].saturation == 5.0
    copy = Manifest(m.camera, m.sample, list(m.images), dict(m.calibration))   # positional
    assert copy.cameras == [other] and len(copy.images) == 4
    third = Camera.look_at([0.0, -0.1, 0.2], [0, 0, 0], [0, 0, 1], 30.0, 16, 12)
    with pytest.raises(ValueError, match="disagree"):
        Manifest(third, m.sample, cameras=[other, third])


def test_two_camera_manifest_round_trip(tmp_path):
    m = _two_camera_manifest()
    m.save(tmp_path)
    raw = json.loads((tmp_path / "manifest.json").read_text())
    assert raw["version"] == 2 and "camera" not in raw and len(raw["cameras"]) == 2
    assert raw["cameras"][1]["name"] == "steep" and "name" not in raw["cameras"][0]
    assert [im["camera"] for im in raw["images"]] == [0, 1] * 6
    back = Manifest.load(tmp_path)
    assert back.n_cameras == 2 and back.cameras[1].name == "steep"
    assert np.allclose(back.cameras[1].position, m.cameras[1].position)
    assert [im.camera for im in back.images] == [im.camera for im in m.images]
    assert np.allclose(back.camera.rotation, m.camera.rotation)
    one = back.for_camera(1)
    assert one.n_cameras == 1 and one.camera is back.cameras[1]
    assert [im.file for im in one.images] == [im.file for im in back.images_of(1)]
    assert all(im.camera == 0 for im in one.images) and back.images_of(1)[0].camera == 1
    with pytest.raises(ValueError, match="camera 2 is not in 0..1"):
        back.for_camera(2)
    # One named camera is written as version 2 too (version 1 has no camera names).
    solo = Manifest(m.cameras[1], m.sample, [])
    assert solo.to_json()["version"] == 2 and Manifest.load(solo.save(tmp_path).parent).camera.name == "steep"


BAD = [
    (lambda d: d["images"][3].update(camera=2), r"images\[3\] \(.*\): camera 2 is not in 0..1"),
    (lambda d: d["images"][3].update(camera=-1), r"images\[3\] .*camera -1 is not in 0..1"),
    (lambda d: d["images"][3].update(camera=1.0), "bad or missing field .*camera must be an integer"),
    (lambda d: d.update(camera=d["cameras"][0]), "gives both camera and cameras"),
    (lambda d: d.update(version=1), "cameras: a list of cameras needs version 2"),
    (lambda d: d.update(version=3), r"unknown capture manifest version 3 \(this build reads versions 1, 2\)"),
    (lambda d: d.update(cameras=[]), "cameras must be a non-empty list"),
    (lambda d: d["cameras"].__setitem__(1, 7), r"cameras\[1\] must be an object"),
    (lambda d: d["cameras"][1].pop("fx"), "bad or missing field"),
    (lambda d: d["cameras"][1].update(width=0), r"cameras\[1\]: camera size and focal length"),
    (lambda d: d["cameras"][1].update(rotation=[[1, 0, 0], [0, 2, 0], [0, 0, 1]]),
     r"cameras\[1\]: camera rotation is not orthonormal"),
]


@pytest.mark.parametrize("edit, message", BAD)
def test_bad_multi_camera_manifests_name_the_file_and_field(tmp_path, edit, message):
    d = _two_camera_manifest().to_json()
    edit(d)
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=f"manifest.json: .*{message}"):
        Manifest.load(tmp_path)


def test_version_1_with_an_image_of_another_camera_is_an_error(tmp_path):
    d = json.loads(json.dumps(V1))
    d["images"][0]["camera"] = 1
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(FormatError, match=r"manifest.json: images\[0\] \(a.exr\): camera 1 is not in 0..0"):
        Manifest.load(tmp_path)
    with pytest.raises(TypeError, match="needs a camera"):
        Manifest(sample=Sample((0.01, 0.01), (2, 2)))
