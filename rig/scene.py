"""The rig scene for Mitsuba: the flat sample with any BSDF, one point light, the camera.

``--material`` accepts (:func:`bsdf_spec`):

- a material folder (``material.json`` inside) → ``tabulated_microfacet``;
- an RGL measured file ``*.bsdf`` → Mitsuba's ``measured``;
- a JSON file holding a Mitsuba BSDF dictionary (``{"type": "roughconductor", …}``);
- a Mitsuba XML file whose top-level object is a BSDF;
- a built-in shorthand: ``diffuse[:ALBEDO]`` (a number or R,G,B) or
  ``roughconductor[:ALPHA]`` (a perfect mirror Fresnel, for tests).

The sample is Mitsuba's ``rectangle`` (local (x, y) ∈ [−1, 1]², normal +z,
uv = ((x + 1)/2, (y + 1)/2)) scaled by size/2: texel (row, col) then covers the world
points microfacet.capture.Sample assigns to it.
"""
from __future__ import annotations

import json
from pathlib import Path

import mitsuba_plugin  # noqa: F401  (libLLVM, variant, tabulated_microfacet)
import mitsuba as mi

from microfacet.capture import Camera, Sample
from microfacet.errors import FormatError


def _numbers(text: str, what: str, spec: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise FormatError(Path(spec), f"{what}: expected a number or R,G,B after ':'")


def bsdf_spec(spec) -> dict:
    """A Mitsuba BSDF dictionary (or loaded object under ``"object"``) for ``spec``."""
    s = str(spec)
    name, _, arg = s.partition(":")
    if name == "diffuse" and not Path(s).exists():
        rgb = _numbers(arg, "diffuse albedo", s) if arg else [0.5]
        rgb = rgb * 3 if len(rgb) == 1 else rgb
        if len(rgb) != 3 or min(rgb) < 0 or max(rgb) > 1:
            raise FormatError(Path(s), "diffuse albedo must be one number or R,G,B in [0, 1]")
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": rgb}}
    if name == "roughconductor" and not Path(s).exists():
        alpha = _numbers(arg, "roughness", s)[0] if arg else 0.2
        return {"type": "roughconductor", "distribution": "ggx", "alpha": alpha, "material": "none"}
    path = Path(s)
    if path.is_dir():
        if not (path / "material.json").is_file():
            raise FormatError(path, "is a folder but not a material folder (no material.json)")
        return {"type": "tabulated_microfacet", "filename": str(path.resolve())}
    if not path.exists():
        raise FormatError(path, "material not found: expected a material folder, a .bsdf "
                                "(RGL measured), a .json or .xml Mitsuba BSDF, or "
                                "diffuse[:ALBEDO] / roughconductor[:ALPHA]")
    suffix = path.suffix.lower()
    if suffix == ".bsdf":
        return {"type": "measured", "filename": str(path.resolve())}
    if suffix == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise FormatError(path, f"not valid JSON ({e})") from e
        if not isinstance(d, dict) or "type" not in d:
            raise FormatError(path, "expected a Mitsuba BSDF dictionary with a 'type'")
        return d
    if suffix == ".xml":
        try:
            obj = mi.load_file(str(path))
        except Exception as e:       # Mitsuba raises RuntimeError with its own message
            raise FormatError(path, f"Mitsuba could not load it ({e})") from e
        if not isinstance(obj, mi.BSDF):
            raise FormatError(path, f"the file's top-level object is a {type(obj).__name__}, "
                                    "not a BSDF")
        return {"object": obj}
    raise FormatError(path, f"unknown material file type {suffix!r}")


def rig_scene_dict(camera: Camera, sample: Sample, bsdf: dict, spp: int = 1) -> dict:
    """The scene: sample rectangle, one point light (moved between renders), camera.

    With ``spp`` = 1 the stratified sampler without jitter puts the single sample at
    the pixel centre (col + ½, row + ½), the convention of microfacet.capture; a point
    light needs no random numbers, so renders are deterministic.
    """
    if abs(camera.fx - camera.fy) > 1e-9 * camera.fx:
        raise ValueError(f"the simulated camera needs square pixels (fx = {camera.fx:g}, "
                         f"fy = {camera.fy:g})")
    bsdf_entry = bsdf["object"] if "object" in bsdf else bsdf
    sampler = ({"type": "stratified", "sample_count": 1, "jitter": False} if spp == 1 else
               {"type": "stratified", "sample_count": spp, "jitter": True})
    return {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {
            "type": "perspective",
            "fov": camera.fov_x_deg, "fov_axis": "x",
            # Mitsuba measures the principal point from the film centre, in film widths
            # and heights, positive towards camera-space +x (left) and +y (up).
            "principal_point_offset_x": (0.5 * camera.width - camera.cx) / camera.width,
            "principal_point_offset_y": (0.5 * camera.height - camera.cy) / camera.height,
            "near_clip": 1e-3, "far_clip": 100.0,
            "to_world": mi.ScalarTransform4f(camera.mitsuba_to_world().tolist()),
            "sampler": sampler,
            "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb",
                     "component_format": "float32"},
        },
        "sample": {
            "type": "rectangle",
            "to_world": mi.ScalarTransform4f().scale([0.5 * sample.size[0], 0.5 * sample.size[1], 1.0]),
            "bsdf": bsdf_entry,
        },
        "light": {"type": "point", "position": [0.0, 0.0, 0.04],
                  "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
    }
