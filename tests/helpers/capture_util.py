"""Ideal captures for tests: a material seen by the 45° camera and a steep one."""
from __future__ import annotations

from pathlib import Path

from microfacet.capture import CaptureImage, Manifest
from microfacet.reference import test_manifest, write_reference_capture


def two_camera_manifest(texels, lights, rig=None) -> Manifest:
    """The reference geometry seen by its 45° camera (0) and a steep one (1: 15° from the
    normal, opposite azimuth), every light shot by both; ``rig`` replaces the rig table."""
    base = test_manifest(texels=texels, lights=lights)
    steep = test_manifest(texels=texels, lights=lights, camera_theta_deg=15.0, camera_phi_deg=180.0).camera
    images = [CaptureImage(im.file.replace(".exr", f"_c{c}.exr"), im.led, im.gantry_mm, im.light_position,
                           im.intensity, im.exposure_s, c) for im in base.images for c in (0, 1)]
    return Manifest(cameras=[base.camera, steep], sample=base.sample, images=images,
                    rig=base.rig if rig is None else rig)


def write_two_camera_capture(folder: Path, mat, texels, lights) -> Path:
    """An ideal capture folder of ``mat`` from :func:`two_camera_manifest`'s two cameras."""
    m = two_camera_manifest(texels, lights)
    for k in (0, 1):
        write_reference_capture(folder, m.for_camera(k), mat)
    m.save(folder)
    return folder
