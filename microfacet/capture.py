"""The capture folder (docs/method.md §4): HDR images plus ``manifest.json``.

The format is device-agnostic: a pinhole camera in the computer-vision convention
(camera x right, y down, z forward; pixel (col, row) has its centre at (col + ½, row + ½)),
a flat sample in the world plane z = 0 centred at the origin with its texel frame on
the world axes (s = +x, t = +y, n = +z), and one point light per image.

    manifest.json
      format, version (1: one camera; 2: a list of cameras)
      camera:  (version 1) width, height, fx, fy, cx, cy (pixels), rotation (3x3
               world→camera), translation (3, world→camera, metres), saturation (pixel
               value), name (optional)
      cameras: (version 2) a list of such cameras; the first is the primary one
      sample:  size (metres, x and y), texels (W, H)
      images:  [{file, led, gantry_mm, light_position (world, metres),
                 intensity (RGB radiant intensity L_q), exposure_s,
                 camera (version 2: index into cameras)}]
      calibration, rig, provenance: free-form dictionaries

One unnamed camera is written as version 1, exactly as older builds wrote it (so they
still read it); several cameras, or a named one, as version 2. Both versions are read.

A pixel value is radiance × exposure_s; ``radiance(image)`` divides it back.
Texel (row, col) of the W × H grid sits at x = (−½ + (col + ½)/W)·size_x,
y = (−½ + (row + ½)/H)·size_y, matching uv = ((col + ½)/W, (row + ½)/H) on Mitsuba's
``rectangle`` scaled by size/2 (see microfacet.material for the uv convention).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError
from .exr import read_channel
from .files import read_format_json, write_text_atomic

FORMAT_NAME = "microfacet-capture"
FORMAT_VERSION = 2
#: The manifest versions this build reads.
READ_VERSIONS = (1, 2)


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
    name: str = ""

    def __post_init__(self):
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)

    @classmethod
    def look_at(cls, origin, target, up, fov_x_deg, width, height, saturation=float("inf"),
                name: str = ""):
        """A centred pinhole camera at ``origin`` looking at ``target``."""
        origin, target, up = (np.asarray(v, dtype=np.float64) for v in (origin, target, up))
        z = target - origin
        z /= np.linalg.norm(z)
        x = np.cross(z, up)          # image right
        x /= np.linalg.norm(x)
        y = np.cross(z, x)           # image down
        rot = np.stack([x, y, z])    # rows: camera axes in world
        f = 0.5 * width / np.tan(0.5 * np.radians(fov_x_deg))
        return cls(width, height, f, f, 0.5 * width, 0.5 * height, rot, -rot @ origin, saturation,
                   name)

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
        if not self.name:
            del d["name"]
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
    camera: int = 0               # index into Manifest.cameras

    def __post_init__(self):
        self.light_position = np.asarray(self.light_position, dtype=np.float64).reshape(3)
        self.intensity = np.asarray(self.intensity, dtype=np.float64).reshape(3)
        if isinstance(self.camera, bool) or not isinstance(self.camera, (int, np.integer)):
            raise TypeError(f"{self.file}: camera must be an integer camera index "
                            f"(got {self.camera!r})")
        self.camera = int(self.camera)

    def to_json(self) -> dict:
        """The image's manifest entry; ``camera`` only when it is not the primary (0)."""
        d = {"file": self.file, "led": int(self.led), "gantry_mm": float(self.gantry_mm),
             "light_position": self.light_position.tolist(),
             "intensity": self.intensity.tolist(), "exposure_s": float(self.exposure_s)}
        if self.camera:
            d["camera"] = self.camera
        return d


class Manifest:
    """A capture folder's description: the cameras, the sample, one entry per image.

    ``cameras`` lists every camera (the primary one first); ``camera`` is the primary
    camera (``cameras[0]``), so single-camera code keeps working. ``Manifest(camera,
    sample, images, ...)`` builds a single-camera manifest, ``Manifest(cameras=[...],
    sample=...)`` a multi-camera one; each image names its camera by index.
    """

    def __init__(self, camera: Camera | None = None, sample: Sample | None = None,
                 images: list[CaptureImage] | None = None, calibration: dict | None = None,
                 rig: dict | None = None, provenance: dict | None = None, *,
                 cameras: list[Camera] | None = None):
        if cameras is None:
            if camera is None:
                raise TypeError("Manifest needs a camera (or cameras=[...])")
            cameras = [camera]
        else:
            cameras = list(cameras)
            if not cameras:
                raise ValueError("Manifest needs at least one camera")
            if camera is not None and camera is not cameras[0]:
                raise ValueError("camera= and cameras= disagree: camera is cameras[0]")
        if sample is None:
            raise TypeError("Manifest needs a sample")
        self.cameras = cameras
        self.sample = sample
        self.images = images if images is not None else []
        self.calibration = calibration if calibration is not None else {}
        self.rig = rig if rig is not None else {}
        self.provenance = provenance if provenance is not None else {}

    @property
    def camera(self) -> Camera:
        """The primary camera (``cameras[0]``)."""
        return self.cameras[0]

    @camera.setter
    def camera(self, value: Camera) -> None:
        self.cameras[0] = value

    @property
    def n_cameras(self) -> int:
        return len(self.cameras)

    def __repr__(self) -> str:
        return (f"Manifest({self.n_cameras} camera(s), sample {self.sample.texels}, "
                f"{len(self.images)} images)")

    def images_of(self, camera: int) -> list[CaptureImage]:
        """The images taken by camera ``camera``, in manifest order."""
        return [im for im in self.images if im.camera == camera]

    def for_camera(self, camera: int) -> "Manifest":
        """A single-camera manifest of camera ``camera``'s images (copies of the entries
        with ``camera = 0``); sample, calibration, rig and provenance are shared."""
        if not 0 <= camera < self.n_cameras:
            raise ValueError(f"camera {camera} is not in 0..{self.n_cameras - 1} "
                             f"(the manifest has {self.n_cameras} camera(s))")
        images = [CaptureImage(im.file, im.led, im.gantry_mm, im.light_position, im.intensity,
                               im.exposure_s, 0) for im in self.images_of(camera)]
        return Manifest(self.cameras[camera], self.sample, images, self.calibration, self.rig,
                        self.provenance)

    def to_json(self) -> dict:
        multi = self.n_cameras > 1 or any(c.name for c in self.cameras)
        d = {"format": FORMAT_NAME, "version": 2 if multi else 1}
        if multi:
            d["cameras"] = [c.to_json() for c in self.cameras]
        else:
            d["camera"] = self.camera.to_json()
        d["sample"] = {"size": list(map(float, self.sample.size)),
                       "texels": list(map(int, self.sample.texels))}
        d["images"] = [im.to_json() | ({"camera": im.camera} if multi else {})
                       for im in self.images]
        d.update(calibration=self.calibration, rig=self.rig, provenance=self.provenance)
        return d

    def save(self, folder) -> Path:
        """Write ``manifest.json`` atomically."""
        return write_text_atomic(Path(folder) / "manifest.json", json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, folder) -> "Manifest":
        """Read and validate ``folder/manifest.json`` (version 1 or 2)."""
        path = Path(folder) / "manifest.json"
        d = read_format_json(path, FORMAT_NAME, None, "capture manifest",
                             missing="file is missing (not a capture folder?)")
        version = d.get("version")
        if version not in READ_VERSIONS:
            raise FormatError(path, f"unknown capture manifest version {version!r} (this "
                                    f"build reads versions {', '.join(map(str, READ_VERSIONS))})")
        if "camera" in d and "cameras" in d:
            raise FormatError(path, "gives both camera and cameras: a manifest has either "
                                    "one camera (version 1) or a cameras list (version 2)")
        if version == 1 and "cameras" in d:
            raise FormatError(path, "cameras: a list of cameras needs version 2")
        single = version == 1 or "camera" in d
        raw = [d.get("camera")] if single else d.get("cameras")
        if not single and (not isinstance(raw, list) or not raw):
            raise FormatError(path, "cameras must be a non-empty list of cameras")
        for k, c in enumerate(raw):
            if not isinstance(c, dict):
                raise FormatError(path, "camera is missing or not an object" if single
                                  else f"cameras[{k}] must be an object")
        try:
            cameras = [Camera.from_json(c) for c in raw]
            m = cls(cameras=cameras,
                    sample=Sample(tuple(d["sample"]["size"]), tuple(d["sample"]["texels"])),
                    images=[CaptureImage(**im) for im in d["images"]],
                    calibration=d.get("calibration", {}), rig=d.get("rig", {}),
                    provenance=d.get("provenance", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(path, f"bad or missing field ({e})") from e
        m.validate(path)
        return m

    def validate(self, path) -> None:
        """Geometric and radiometric sanity; errors name ``path`` and the field."""
        for k, c in enumerate(self.cameras):
            tag = "camera" if self.n_cameras == 1 else f"cameras[{k}]"
            if c.width <= 0 or c.height <= 0 or c.fx <= 0 or c.fy <= 0:
                raise FormatError(path, f"{tag}: camera size and focal length must be positive")
            if not np.allclose(c.rotation @ c.rotation.T, np.eye(3), atol=1e-6):
                raise FormatError(path, f"{tag}: camera rotation is not orthonormal")
        if min(self.sample.size) <= 0 or min(self.sample.texels) <= 0:
            raise FormatError(path, "sample size and texel grid must be positive")
        names = [im.file for im in self.images]
        if len(set(names)) != len(names):
            raise FormatError(path, "an image file is listed twice")
        for k, im in enumerate(self.images):
            if not 0 <= im.camera < self.n_cameras:
                raise FormatError(path, f"images[{k}] ({im.file}): camera {im.camera} is not "
                                        f"in 0..{self.n_cameras - 1} (the manifest has "
                                        f"{self.n_cameras} camera(s))")
            if im.light_position[2] <= 0:
                raise FormatError(path, f"{im.file}: light is not above the sample plane")
            if np.any(~np.isfinite(im.intensity)) or np.any(im.intensity <= 0):
                raise FormatError(path, f"{im.file}: light intensity must be positive")
            if not im.exposure_s > 0:
                raise FormatError(path, f"{im.file}: exposure must be positive")


def radiance(folder, image: CaptureImage) -> np.ndarray:
    """The image's linear radiance (H, W, 3): pixel value / exposure."""
    return read_channel(Path(folder) / image.file, "RGB") / image.exposure_s
