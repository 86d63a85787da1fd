"""Render a given manifest's images with Mitsuba (no controllers): the fitter's round
trip uses this to simulate a capture for a list of light positions it already knows.

Each image is the rig scene (:mod:`rig.scene`) seen by the image's camera (one compiled
Mitsuba scene per camera of the manifest) and lit by the image's point light, pixel
value = radiance × exposure_s, written atomically; the manifest is saved at the end.
Images already present and readable are kept (resume). The LED bar is not rendered
(:mod:`microfacet.occlusion` masks what it would hide).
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

    Parameters
    ----------
    folder : path
        The capture folder to write (docs/method.md §4).
    manifest : Manifest
        The cameras, sample and light positions; each image is rendered from its own
        camera (``image.camera``).
    bsdf : dict, mi.BSDF or str
        A Mitsuba BSDF dictionary, a loaded mi.BSDF, or a --material spec.
    progress, spp, resume
        Progress bar; samples per pixel; keep images already there and readable.
    """
    from .camera import MitsubaRenderer
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entry = _bsdf_entry(bsdf)
    renderers = {}
    for k, im in enumerate(tqdm(manifest.images, desc="render capture", unit="img",
                                disable=not progress)):
        cam = manifest.cameras[im.camera]
        path = folder / im.file
        if resume and image_is_good(path, (cam.height, cam.width, 3)):
            continue
        if im.camera not in renderers:
            renderers[im.camera] = MitsubaRenderer(cam, manifest.sample, entry, spp)
        img = renderers[im.camera].radiance(im.light_position, im.intensity, seed=k) * im.exposure_s
        sat = cam.saturation
        write_exr(path, {"RGB": np.minimum(img, sat) if np.isfinite(sat) else img})
    manifest.provenance = {**manifest.provenance, "renderer": "rig.simulate (Mitsuba)"}
    manifest.save(folder)
    return folder
