"""Calibration of the LED intensities L_q from a white diffuse reference (docs/method.md §4).

A capture of a Lambertian target of known albedo a (Spectralon, a white tile) gives,
through the inverse point-light formula of docs/method.md §5.1 (microfacet.radiometry),

    ρ_q(x) = I_q(x) ||P_q − x||² / (L_q^nominal (n·i_q))  =  g_q · a/π

so each image yields the ratio g_q of the LED's true to its nominal intensity (per
RGB channel, a median over the reference's interior pixels, saturated pixels left
out). LED n's intensity is the median of g over all its images times the nominal
intensity. Colour: the calibrated intensities are camera (linear sRGB) values; their
chromaticity and correlated colour temperature are computed with colour-science and
recorded, so a LED with a colour shift shows up.
"""
from __future__ import annotations

import warnings

import numpy as np

from microfacet import radiometry
from microfacet.capture import Manifest, radiance
from microfacet.errors import FormatError
from microfacet.reference import plane_hits


def interior_pixels(manifest: Manifest, margin: float = 0.05):
    """Flat pixel indices and plane points of the pixels whose centre ray meets the sample
    at least ``margin`` (a fraction of its size) inside its edges."""
    pix, x, _, _ = plane_hits(manifest)
    half = 0.5 * np.asarray(manifest.sample.size) * (1.0 - 2.0 * margin)
    keep = (np.abs(x[:, 0]) < half[0]) & (np.abs(x[:, 1]) < half[1])
    return pix[keep], x[keep]


def led_colour(intensity_rgb) -> dict:
    """Chromaticity xy and CCT (K) of linear-sRGB intensities (colour-science)."""
    import colour
    rgb = np.atleast_2d(np.asarray(intensity_rgb, dtype=np.float64))
    xyz = colour.RGB_to_XYZ(rgb, colour.RGB_COLOURSPACES["sRGB"])
    xy = colour.XYZ_to_xy(xyz)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cct = colour.xy_to_CCT(xy, method="McCamy 1992")
    return {"xy": np.round(xy, 6).tolist(), "cct_K": np.round(np.atleast_1d(cct), 1).tolist()}


def image_gains(folder, manifest: Manifest, albedo, margin: float = 0.05) -> np.ndarray:
    """g (n_images, 3): true / recorded intensity of every image of a white reference."""
    albedo = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (3,))
    pix, x = interior_pixels(manifest, margin)
    if len(pix) < 10:
        raise FormatError(folder, "the white reference covers too few pixels to calibrate")
    gains = np.empty((len(manifest.images), 3))
    sat = manifest.camera.saturation
    for k, im in enumerate(manifest.images):
        rad = radiance(folder, im).reshape(-1, 3)[pix]
        wi, dist2 = radiometry.light_directions(im.light_position[None], x)
        rho = radiometry.brdf_from_radiance(rad[None], im.intensity[None], wi, dist2)[0]
        ok = np.all(np.isfinite(rho), axis=-1)
        if np.isfinite(sat):
            ok &= np.all(rad * im.exposure_s < 0.98 * sat, axis=-1)
        if ok.sum() < 10:
            raise FormatError(folder / im.file, "too few unsaturated reference pixels to calibrate")
        gains[k] = np.median(rho[ok], axis=0) / (albedo / np.pi)
    return gains


def calibrate(folder, manifest: Manifest, albedo, led_count: int, level: int,
              margin: float = 0.05) -> dict:
    """Per-LED RGB intensities (at level 255) from a white-reference capture."""
    gains = image_gains(folder, manifest, albedo, margin)
    leds = np.array([im.led for im in manifest.images])
    recorded = np.array([im.intensity for im in manifest.images])
    intensity = np.full((led_count, 3), np.nan)
    spread = np.full(led_count, np.nan)
    for n in np.unique(leds):
        sel = leds == n
        true = recorded[sel] * gains[sel] * (255.0 / level)
        intensity[n] = np.median(true, axis=0)
        spread[n] = float(np.max(np.abs(true / intensity[n] - 1.0)))
    measured = ~np.isnan(intensity[:, 0])
    mean = intensity[measured].mean(axis=0)
    return {
        "method": "white diffuse reference (docs/method.md §5.1 inverted for L_q)",
        "reference_albedo": np.broadcast_to(np.asarray(albedo, float), (3,)).tolist(),
        "reference_capture": str(folder),
        "led_intensity_w_sr": [None if not m else v.tolist() for m, v in zip(measured, intensity)],
        "led_relative_intensity": [None if not m else (v / mean).tolist()
                                   for m, v in zip(measured, intensity)],
        "max_deviation_between_images": [None if not m else float(s)
                                         for m, s in zip(measured, spread)],
        "colour": led_colour(intensity[measured]),
        "level": int(level),
    }


def intensities_from_calibration(calibration: dict, led_count: int):
    """(led_count, 3) intensities at level 255 from a calibration dict (NaN rows for LEDs
    it does not cover) and the list of those LEDs."""
    vals = calibration.get("led_intensity_w_sr")
    if not isinstance(vals, list) or len(vals) != led_count:
        raise ValueError(f"calibration covers {len(vals) if isinstance(vals, list) else 0} LEDs, "
                         f"the rig has {led_count}")
    missing = [n for n, v in enumerate(vals) if v is None]
    out = np.array([[np.nan] * 3 if v is None else v for v in vals], dtype=np.float64)
    return out, missing
