"""Small scenes as ``mi.load_dict`` dictionaries: the material preview (a sphere on a
plane) under a point light or an environment map. The XML twin is scenes/preview.xml."""
from __future__ import annotations

import mitsuba as mi
import numpy as np


def sky_envmap(width: int = 128, height: int = 64, sun_dir=(0.4, 0.5, 0.77)) -> mi.Bitmap:
    """A procedural HDR sky: blue gradient, warm horizon, a small bright sun.

    Lat-long in Mitsuba's convention (the envmap's +y is up in its local frame).
    """
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    theta, phi = np.meshgrid(v * np.pi, u * 2 * np.pi, indexing="ij")
    d = np.stack([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)], -1)
    up = np.clip(d[..., 1], -1, 1)
    sky = np.where(up[..., None] > 0,
                   (1 - up[..., None]) * np.array([1.0, 0.8, 0.6]) + up[..., None] * np.array([0.3, 0.5, 1.0]),
                   np.array([0.15, 0.12, 0.1]))
    s = np.asarray(sun_dir, float)
    s = s / np.linalg.norm(s)
    sun = np.exp((d @ s - 1.0) / 0.002)[..., None] * np.array([60.0, 55.0, 45.0])
    return mi.Bitmap((sky + sun).astype(np.float32))


def preview_scene(bsdf: dict, light: str = "point", resolution=(128, 96), spp: int = 16,
                  integrator: str = "direct", sphere_bsdf: dict | None = None) -> dict:
    """A sphere on a plane, both with ``bsdf`` (the sphere with ``sphere_bsdf`` if given)."""
    w, h = resolution
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": {"type": integrator},
        "sensor": {
            "type": "perspective", "fov": 35,
            "to_world": T().look_at(origin=[0, -5.5, 3.2], target=[0, 0, -0.2], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "sphere": {"type": "sphere", "radius": 1.0, "bsdf": sphere_bsdf or bsdf},
        "plane": {"type": "rectangle", "to_world": T().translate([0, 0, -1]).scale(3.0),
                  "bsdf": bsdf},
    }
    if light == "point":
        scene["light"] = {"type": "point", "position": [2.0, -2.0, 4.0],
                          "intensity": {"type": "rgb", "value": [60.0, 60.0, 60.0]}}
    elif light == "envmap":
        scene["light"] = {"type": "envmap", "bitmap": sky_envmap(),
                          "to_world": T().rotate([1, 0, 0], 90)}
    else:
        raise ValueError(f"unknown light {light!r} (point or envmap)")
    return scene
