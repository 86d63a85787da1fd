"""The LED bar between a camera and the sample (docs/method.md §4).

The LED bar hangs over the sample and moves with the gantry, so on some images it stands
between a camera and part of the sample: those pixels see the bar, not the sample, and
no BRDF sample may be taken from them. The test is pure geometry (no image content): the
bar is a box

    x ∈ P_x ± width/2,   y ∈ ±(count · pitch / 2 + margin),   z ∈ [P_z, P_z + thickness]

around the image's light position P (the LEDs sit on the bar's underside, centred on
y = 0 as ``rig.config`` places them), and a texel is *occluded* in an image when the
segment from the texel centre to that image's camera centre passes through the box.

The bar's size comes from the ``leds`` section of the manifest's ``rig`` dictionary
(``count``, ``pitch_mm``, ``bar_width_mm``, ``bar_thickness_mm``, ``bar_margin_mm``; the
last three default to :data:`DEFAULT_BAR_WIDTH_MM` etc.). A manifest whose ``rig`` does
not describe LEDs (e.g. :func:`microfacet.reference.test_manifest`) has no bar, and a
bar width of 0 disables the test. The rig's simulated camera does not render the bar;
the fitter masks the occluded samples (:func:`fitter.samples.extract_samples`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Defaults of the rig keys ``leds.bar_width_mm`` (along x), ``leds.bar_thickness_mm``
#: (along z, above the LEDs) and ``leds.bar_margin_mm`` (beyond the end LEDs, along y).
DEFAULT_BAR_WIDTH_MM = 10.0
DEFAULT_BAR_THICKNESS_MM = 5.0
DEFAULT_BAR_MARGIN_MM = 5.0


@dataclass(frozen=True)
class LedBar:
    """The bar as a box in metres: ``length`` along y (centred on y = 0), ``width``
    along x (centred on the light), ``thickness`` along z (upwards from the light)."""

    length: float
    width: float
    thickness: float

    def boxes(self, light_positions) -> tuple[np.ndarray, np.ndarray]:
        """Corners (lo, hi), each (Q, 3), of the bar of each image's light position."""
        p = np.atleast_2d(np.asarray(light_positions, dtype=np.float64))
        half = np.array([0.5 * self.width, 0.5 * self.length, 0.0])
        lo = np.column_stack([p[:, 0] - half[0], np.full(len(p), -half[1]), p[:, 2]])
        hi = np.column_stack([p[:, 0] + half[0], np.full(len(p), half[1]), p[:, 2] + self.thickness])
        return lo, hi


def bar_from_rig(rig: dict) -> LedBar | None:
    """The LED bar a rig description (a manifest's ``rig``) describes, or None."""
    leds = rig.get("leds") if isinstance(rig, dict) else None
    if not isinstance(leds, dict) or "count" not in leds or "pitch_mm" not in leds:
        return None
    width = float(leds.get("bar_width_mm", DEFAULT_BAR_WIDTH_MM))
    if width <= 0:
        return None
    length = float(leds["count"]) * float(leds["pitch_mm"]) \
        + 2.0 * float(leds.get("bar_margin_mm", DEFAULT_BAR_MARGIN_MM))
    thickness = float(leds.get("bar_thickness_mm", DEFAULT_BAR_THICKNESS_MM))
    return LedBar(length * 1e-3, width * 1e-3, max(thickness, 0.0) * 1e-3)


def segments_hit_boxes(points, ends, lo, hi) -> np.ndarray:
    """(Q, N) bool: does the segment from ``points[n]`` to ``ends[q]`` cross box q?

    ``points`` (N, 3), ``ends`` (Q, 3), ``lo``/``hi`` (Q, 3): the slab method, one axis
    at a time so memory stays at a few (Q, N) arrays. Touching the box's surface only
    (a zero-length overlap) is not a crossing.
    """
    x = np.asarray(points, dtype=np.float64)
    e = np.asarray(ends, dtype=np.float64)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    shape = (len(e), len(x))
    t_in, t_out = np.zeros(shape), np.ones(shape)
    for a in range(3):
        o = x[None, :, a]
        d = e[:, None, a] - o
        flat = d == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[:, None, a] - o) / d
            t2 = (hi[:, None, a] - o) / d
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        if flat.any():
            within = (o >= lo[:, None, a]) & (o <= hi[:, None, a])
            near = np.where(flat, np.where(within, -np.inf, np.inf), near)
            far = np.where(flat, np.where(within, np.inf, -np.inf), far)
        np.maximum(t_in, near, out=t_in)
        np.minimum(t_out, far, out=t_out)
    return t_in < t_out


def occluded(manifest, points, images=None) -> np.ndarray:
    """(Q, N) bool: is the line of sight from ``points`` (N, 3, world metres, usually
    texel centres) to each image's camera blocked by that image's LED bar?

    Parameters
    ----------
    manifest : microfacet.capture.Manifest
        Gives the cameras (``images[q].camera`` indexes ``manifest.cameras``), the light
        positions and, through ``manifest.rig["leds"]``, the bar's size.
    points : array (N, 3)
        World points on the sample.
    images : list of CaptureImage, optional
        The images to test (default: all of the manifest's, in order).

    Returns
    -------
    ndarray of bool, shape (Q, N)
        All False when the manifest describes no bar (see the module docstring).
    """
    images = manifest.images if images is None else images
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    bar = bar_from_rig(manifest.rig)
    if bar is None or not images:
        return np.zeros((len(images), len(points)), bool)
    lights = np.stack([im.light_position for im in images])
    eyes = np.stack([manifest.cameras[im.camera].position for im in images])
    lo, hi = bar.boxes(lights)
    return segments_hit_boxes(points, eyes, lo, hi)
