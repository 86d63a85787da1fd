"""The capture folder (docs/method.md §4): HDR images plus ``manifest.json``.

The format is device-agnostic: a pinhole camera in the computer-vision convention
(camera x right, y down, z forward; pixel (col, row) has its centre at (col + ½, row + ½)),
a flat sample in the world plane z = 0 centred at the origin with its texel frame on
the world axes (s = +x, t = +y, n = +z), and one point light per image.

    manifest.json
      format, version
      camera:  width, height, fx, fy, cx, cy (pixels), rotation (3x3 world→camera),
               translation (3, world→camera, metres), saturation (pixel value)
      sample:  size (metres, x and y), texels (W, H)
      images:  [{file, led, gantry_mm, light_position (world, metres),
                 intensity (RGB radiant intensity L_q), exposure_s}]
      calibration, rig, provenance: free-form dictionaries

A pixel value is radiance × exposure_s; ``radiance(image)`` divides it back.
Texel (row, col) of the W × H grid sits at x = (−½ + (col + ½)/W)·size_x,
y = (−½ + (row + ½)/H)·size_y, matching uv = ((col + ½)/W, (row + ½)/H) on Mitsuba's
``rectangle`` scaled by size/2 (see microfacet.material for the uv convention).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import FormatError
from .exr import read_channel
from .files import read_format_json, write_text_atomic

FORMAT_NAME = "microfacet-capture"
FORMAT_VERSION = 1


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    rotation: np.ndarray      # (3, 3) world → camera
    translation: np.ndarray   # (3,)   world → camera
    saturation: float = float("inf")

    def __post_init__(self):
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)

    @classmethod
    def look_at(cls, origin, target, up, fov_x_deg, width, height, saturation=float("inf")):
        """A centred pinhole camera at ``origin`` looking at ``target``."""
        origin, target, up = (np.asarray(v, dtype=np.float64) for v in (origin, target, up))
        z = target - origin
        z /= np.linalg.norm(z)
        x = np.cross(z, up)          # image right
        x /= np.linalg.norm(x)
        y = np.cross(z, x)           # image down
        rot = np.stack([x, y, z])    # rows: camera axes in world
        f = 0.5 * width / np.tan(0.5 * np.radians(fov_x_deg))
        return cls(width, height, f, f, 0.5 * width, 0.5 * height, rot, -rot @ origin, saturation)

    @property
    def position(self) -> np.ndarray:
        """Centre of projection in world coordinates."""
        return -self.rotation.T @ self.translation

    @property
    def fov_x_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(0.5 * self.width / self.fx)))

    def project(self, points) -> np.ndarray:
        """Continuous pixel coordinates (..., 2) = (x right, y down) of world points."""
        pc = np.asarray(points) @ self.rotation.T + self.translation
        return np.stack([self.fx * pc[..., 0] / pc[..., 2] + self.cx,
                         self.fy * pc[..., 1] / pc[..., 2] + self.cy], axis=-1)

    def mitsuba_to_world(self) -> np.ndarray:
        """4x4 camera-to-world matrix in Mitsuba's convention (camera x left, y up)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T @ np.diag([-1.0, -1.0, 1.0])
        m[:3, 3] = self.position
        return m

    def to_json(self) -> dict:
        d = asdict(self)
        d["rotation"] = self.rotation.tolist()
        d["translation"] = self.translation.tolist()
        d["saturation"] = None if not np.isfinite(self.saturation) else self.saturation
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        d = dict(d)
        d["saturation"] = float("inf") if d.get("saturation") is None else float(d["saturation"])
        return cls(**d)


@dataclass
class Sample:
    size: tuple[float, float]     # metres along x and y
    texels: tuple[int, int]       # (W, H)

    def texel_positions(self) -> np.ndarray:
        """World positions of the texel centres, shape (H, W, 3)."""
        w, h = self.texels
        x = (-0.5 + (np.arange(w) + 0.5) / w) * self.size[0]
        y = (-0.5 + (np.arange(h) + 0.5) / h) * self.size[1]
        xx, yy = np.meshgrid(x, y)
        return np.stack([xx, yy, np.zeros_like(xx)], axis=-1)


@dataclass
class CaptureImage:
    file: str
    led: int
    gantry_mm: float
    light_position: np.ndarray    # (3,) world, metres
    intensity: np.ndarray         # (3,) RGB radiant intensity L_q
    exposure_s: float = 1.0

    def __post_init__(self):
        self.light_position = np.asarray(self.light_position, dtype=np.float64).reshape(3)
        self.intensity = np.asarray(self.intensity, dtype=np.float64).reshape(3)

    def to_json(self) -> dict:
        return {"file": self.file, "led": int(self.led), "gantry_mm": float(self.gantry_mm),
                "light_position": self.light_position.tolist(),
                "intensity": self.intensity.tolist(), "exposure_s": float(self.exposure_s)}


@dataclass
class Manifest:
    camera: Camera
    sample: Sample
    images: list[CaptureImage] = field(default_factory=list)
    calibration: dict = field(default_factory=dict)
    rig: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                "camera": self.camera.to_json(),
                "sample": {"size": list(map(float, self.sample.size)),
                           "texels": list(map(int, self.sample.texels))},
                "images": [im.to_json() for im in self.images],
                "calibration": self.calibration, "rig": self.rig, "provenance": self.provenance}

    def save(self, folder) -> Path:
        """Write ``manifest.json`` atomically."""
        return write_text_atomic(Path(folder) / "manifest.json", json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, folder) -> "Manifest":
        path = Path(folder) / "manifest.json"
        d = read_format_json(path, FORMAT_NAME, FORMAT_VERSION, "capture manifest",
                             missing="file is missing (not a capture folder?)")
        try:
            m = cls(camera=Camera.from_json(d["camera"]),
                    sample=Sample(tuple(d["sample"]["size"]), tuple(d["sample"]["texels"])),
                    images=[CaptureImage(**im) for im in d["images"]],
                    calibration=d.get("calibration", {}), rig=d.get("rig", {}),
                    provenance=d.get("provenance", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(path, f"bad or missing field ({e})") from e
        m.validate(path)
        return m

    def validate(self, path) -> None:
        c = self.camera
        if c.width <= 0 or c.height <= 0 or c.fx <= 0 or c.fy <= 0:
            raise FormatError(path, "camera size and focal length must be positive")
        if not np.allclose(c.rotation @ c.rotation.T, np.eye(3), atol=1e-6):
            raise FormatError(path, "camera rotation is not orthonormal")
        if min(self.sample.size) <= 0 or min(self.sample.texels) <= 0:
            raise FormatError(path, "sample size and texel grid must be positive")
        names = [im.file for im in self.images]
        if len(set(names)) != len(names):
            raise FormatError(path, "an image file is listed twice")
        for im in self.images:
            if im.light_position[2] <= 0:
                raise FormatError(path, f"{im.file}: light is not above the sample plane")
            if np.any(~np.isfinite(im.intensity)) or np.any(im.intensity <= 0):
                raise FormatError(path, f"{im.file}: light intensity must be positive")
            if not im.exposure_s > 0:
                raise FormatError(path, f"{im.file}: exposure must be positive")


def radiance(folder, image: CaptureImage) -> np.ndarray:
    """The image's linear radiance (H, W, 3): pixel value / exposure."""
    return read_channel(Path(folder) / image.file, "RGB") / image.exposure_s
