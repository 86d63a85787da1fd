"""The LED bar's occlusion of the camera's view (microfacet.occlusion) against a brute-force
segment/box test."""
from __future__ import annotations

import numpy as np

from microfacet.capture import Camera, CaptureImage, Manifest, Sample
from microfacet.occlusion import (DEFAULT_BAR_WIDTH_MM, LedBar, bar_from_rig, occluded,
                                  segments_hit_boxes)


def brute_force_hit(a, b, lo, hi) -> bool:
    """Does segment a→b pass through the box [lo, hi]? Face by face: where the segment
    crosses each face's plane, is the crossing inside that face (open rectangle)?"""
    d = b - a
    for axis in range(3):
        if d[axis] == 0:
            continue
        for plane in (lo[axis], hi[axis]):
            t = (plane - a[axis]) / d[axis]
            if not 0 <= t <= 1:
                continue
            p = a + t * d
            others = [k for k in range(3) if k != axis]
            if all(lo[k] < p[k] < hi[k] for k in others):
                return True
    return False


def test_slab_test_equals_brute_force(rng):
    lo = rng.uniform(-1, 0, (40, 3))
    hi = lo + rng.uniform(0.1, 1.0, (40, 3))
    pts = rng.uniform(-2, 2, (60, 3))
    ends = rng.uniform(-2, 2, (40, 3))
    pts[:10, 1] = ends[0, 1]                   # segments parallel to a slab, in and out of it
    ends[1, 2] = pts[10, 2]
    got = segments_hit_boxes(pts, ends, lo, hi)
    want = np.array([[brute_force_hit(pts[n], ends[q], lo[q], hi[q]) for n in range(len(pts))]
                     for q in range(len(ends))])
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def test_segment_ending_before_the_box_is_not_occluded():
    lo, hi = np.array([[-1.0, -1, 1]]), np.array([[1.0, 1, 2]])
    assert not segments_hit_boxes([[0.0, 0, 0]], [[0.0, 0, 0.9]], lo, hi)[0, 0]
    assert segments_hit_boxes([[0.0, 0, 0]], [[0.0, 0, 3]], lo, hi)[0, 0]
    assert not segments_hit_boxes([[0.0, 0, 0]], [[3.0, 0, 0.5]], lo, hi)[0, 0]


def test_bar_from_the_rig_description():
    assert bar_from_rig({}) is None and bar_from_rig({"kind": "test_manifest"}) is None
    bar = bar_from_rig({"leds": {"count": 40, "pitch_mm": 3.0}})
    assert bar.length == (120 + 10) * 1e-3 and bar.width == DEFAULT_BAR_WIDTH_MM * 1e-3
    assert bar_from_rig({"leds": {"count": 4, "pitch_mm": 3.0, "bar_width_mm": 0}}) is None
    lo, hi = LedBar(0.1, 0.01, 0.005).boxes([[0.02, 0.03, 0.04]])
    np.testing.assert_allclose(lo, [[0.015, -0.05, 0.04]])
    np.testing.assert_allclose(hi, [[0.025, 0.05, 0.045]])


def test_steep_camera_behind_the_bar():
    """A camera at 75° elevation, the bar passing between it and part of the sample:
    exactly the texels whose line of sight crosses the box are occluded."""
    el = np.radians(75.0)
    eye = 0.3 * np.array([-np.cos(el), 0.0, np.sin(el)])
    cam = Camera.look_at(eye, [0, 0, 0], [0, 0, 1], 12.0, 80, 60)
    sample = Sample((0.04, 0.04), (16, 16))
    xs = np.linspace(-0.06, 0.06, 25)
    images = [CaptureImage(f"i{k}.exr", 0, 1000 * x, [x, 0.0, 0.04], [0.01] * 3) for k, x in enumerate(xs)]
    rig = {"leds": {"count": 6, "pitch_mm": 16.0, "bar_width_mm": 10.0, "bar_thickness_mm": 5.0,
                    "bar_margin_mm": 5.0}}
    m = Manifest(cam, sample, images, rig=rig)
    x = sample.texel_positions().reshape(-1, 3)
    occ = occluded(m, x)
    assert occ.shape == (25, 256)
    assert occ.any(axis=1).sum() >= 3 and not occ.all(axis=1).any()     # the bar sweeps past
    lo, hi = LedBar(0.106, 0.01, 0.005).boxes([im.light_position for im in images])
    checked = [(q, n) for q in range(0, 25, 3) for n in range(0, 256, 7)]
    for q, n in checked:
        assert occ[q, n] == brute_force_hit(x[n], eye, lo[q], hi[q]), (q, n)
    assert 10 < sum(occ[q, n] for q, n in checked) < len(checked) - 10
    # Without a bar description (a test manifest) nothing is occluded.
    assert not occluded(Manifest(cam, sample, images), x).any()
