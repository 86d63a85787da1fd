"""Render a given manifest's images with Mitsuba (no controllers): the fitter's round
trip uses this to simulate a capture for a list of light positions it already knows.

Each image is the rig scene (:mod:`rig.scene`) lit by the image's point light, pixel
value = radiance × exposure_s, written atomically; the manifest is saved at the end.
Images already present and readable are kept (resume).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from microfacet.capture import Manifest
from microfacet.exr import write_exr

from .session import image_is_good


def _bsdf_entry(bsdf) -> dict:
    import mitsuba as mi
    if isinstance(bsdf, mi.BSDF):
        return {"object": bsdf}
    if isinstance(bsdf, (str, Path)):
        from .scene import bsdf_spec
        return bsdf_spec(bsdf)
    return dict(bsdf)


def simulate_capture(folder, manifest: Manifest, bsdf, progress: bool = True, spp: int = 1,
                     resume: bool = True) -> Path:
    """Write ``folder``: one Mitsuba-rendered image per manifest entry, and the manifest.
    ``bsdf``: a Mitsuba BSDF dictionary, a loaded mi.BSDF, or a --material spec."""
    from .camera import MitsubaRenderer
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cam = manifest.camera
    renderer = MitsubaRenderer(cam, manifest.sample, _bsdf_entry(bsdf), spp)
    shape = (cam.height, cam.width, 3)
    sat = cam.saturation
    for k, im in enumerate(tqdm(manifest.images, desc="render capture", unit="img",
                                disable=not progress)):
        path = folder / im.file
        if resume and image_is_good(path, shape):
            continue
        img = renderer.radiance(im.light_position, im.intensity, seed=k) * im.exposure_s
        write_exr(path, {"RGB": np.minimum(img, sat) if np.isfinite(sat) else img})
    manifest.provenance = {**manifest.provenance, "renderer": "rig.simulate (Mitsuba)"}
    manifest.save(folder)
    return folder
