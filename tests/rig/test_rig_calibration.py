"""Calibration of the per-LED intensities from a white reference (issue 3, test 3), and
the tethered-camera seam."""
from __future__ import annotations

import re
import threading

import numpy as np
import pytest

from microfacet.exr import write_exr
from rig.calibration import led_colour
from rig.camera import FolderWatcherCamera
from rig.capture import run_capture
from rig.config import RigConfig
from rig.emulator import world
from rig.errors import CameraError
from rig_util import small_rig, urls


def test_calibration_recovers_the_led_spread(tmp_path):
    rig_path = small_rig(tmp_path, camera={"shot_noise": 1e-3, "read_noise": 1e-4},
                         leds={"count": 8, "pitch_mm": 12.0})
    rig = RigConfig.load(rig_path)
    g, led = urls(leds=8, led_opts="spread=0.08&seed=4")
    ref = run_capture(tmp_path / "white", "diffuse:0.95", rig_path, g, led, progress=False,
              reference=[0.95] * 3)
    w = world(re.search(r"world=(\w+)", g).group(1))
    truth = rig.nominal_intensity(255) * w.led_gain
    assert np.std(w.led_gain) > 0.04                   # the spread is really there
    got = np.array(ref.calibration["led_intensity_w_sr"])
    assert np.max(np.abs(got / truth - 1)) < 0.01
    # Every image of the reference now carries its LED's calibrated intensity.
    for im in ref.images:
        assert im.intensity == pytest.approx(got[im.led] * rig.leds["level"] / 255)
    # A sample captured with that calibration records the true intensities.
    g2, led2 = urls(leds=8, world=w.name)
    m = run_capture(tmp_path / "obj", "roughconductor:0.3", rig_path, g2, led2, progress=False,
            calibration=tmp_path / "white")
    for im in m.images:
        assert np.allclose(im.intensity, truth[im.led], rtol=0.01)
    assert m.calibration["reference_albedo"] == [0.95] * 3
    # Without calibration the recorded (nominal) intensity is off by the spread.
    assert np.max(np.abs(w.led_gain - 1)) > 0.03


def test_led_colour_with_colour_science():
    c = led_colour([[1.0, 1.0, 1.0], [1.0, 0.8, 0.6]])
    assert c["xy"][0] == pytest.approx([0.3127, 0.3290], abs=2e-4)       # D65 white point
    assert c["cct_K"][0] == pytest.approx(6504, abs=5)
    assert c["cct_K"][1] < 5000                                           # a warmer LED


def test_folder_watcher_camera(tmp_path):
    cam = RigConfig.load().with_overrides(camera={"width": 16, "height": 12, "fov_x_deg": 30}).camera()
    backend = FolderWatcherCamera(tmp_path, cam, timeout_s=5.0, settle_s=0.02)
    img = np.random.default_rng(0).random((12, 16, 3)).astype(np.float32)
    shots = []

    def tethering_software(exposure_s):
        shots.append(exposure_s)
        threading.Timer(0.1, lambda: write_exr(tmp_path / "DSC_0001.exr", {"RGB": img})).start()

    backend.trigger = tethering_software
    assert np.array_equal(backend.capture(0.25, seed=0), img) and shots == [0.25]
    backend.trigger, backend.timeout_s = None, 0.2
    with pytest.raises(CameraError, match="no new image"):
        backend.capture(0.25, seed=1)
