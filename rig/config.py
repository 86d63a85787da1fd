"""The rig description file (JSON or TOML) and the rig geometry of docs/method.md §4.

World frame: the sample lies in z = 0 centred at the origin (microfacet.capture). The LED
bar runs along world y at height ``leds.height_mm``; LED n sits at
y = (n − (count − 1)/2)·pitch. The gantry moves the bar along world x; the bar is at
world x = ``gantry.origin_world_mm`` + X when the controller reports machine position
X (GRBL ``MPos``). So

    P_q = (x0 + X_reported, (n − (N−1)/2)·pitch, h)  (millimetres → metres)

is computed from the position the controller *reports*, never from the commanded one
(they differ by step quantisation, and by anything that went wrong).

File layout (all lengths in millimetres; see ``scenes/rig.json`` and docs/rig.md)::

    format = "microfacet-rig", version = 1 or 2, name
    leds:    count, pitch_mm, height_mm, level (0-255), nominal_intensity_w_sr (RGB at
             level 255), nominal_current_ma, disabled (list of LED indices),
             bar_width_mm, bar_thickness_mm, bar_margin_mm (the bar as a box, for the
             occlusion test of microfacet.occlusion)
    gantry:  axis, travel_mm [lo, hi], start_mm, stop_mm, step_mm, feed_mm_min,
             origin_world_mm, tolerance_mm, response_timeout_s, poll_s, retries,
             homing_timeout_s, home, unlock, machine_space, boot_timeout_s,
             reconnect_timeout_s (rig.config_gantry)
    camera:  width, height, fov_x_deg, elevation_deg, azimuth_deg, distance_mm,
             target_mm [x, y, z], exposures_s (list: HDR brackets), saturation,
             spp, read_noise, shot_noise, name (optional)
    cameras: (version 2, instead of camera) a list of such tables, one per camera;
             the first is the primary camera (``RigConfig.camera()``)
    sample:  size_mm [x, y], texels [W, H]
    reference: albedo (number or RGB): the white diffuse target used for calibration
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microfacet.capture import Camera, Sample
from microfacet.errors import FormatError
from microfacet.occlusion import (DEFAULT_BAR_MARGIN_MM, DEFAULT_BAR_THICKNESS_MM,
                                  DEFAULT_BAR_WIDTH_MM)

from .config_gantry import GANTRY_ADDED_KEYS, GANTRY_SCHEMA, validate_gantry

FORMAT_NAME = "microfacet-rig"
FORMAT_VERSION = 2
#: The rig file versions this build reads (version 1 has a single ``camera`` table).
READ_VERSIONS = (1, 2)

#: The default rig description shipped with the project.
DEFAULT_RIG = Path(__file__).resolve().parents[1] / "scenes" / "rig.json"

#: Smallest angle between the view direction and the normal (docs/method.md §4: the camera
#: must be oblique, so that one texel's half vectors cover an off-centre patch).
MIN_OBLIQUE_DEG = 10.0

# Section → {key: (type, required, default)}. Types: "int", "float", "vec2", "vec3",
# "rgb", "list_int", "list_float", "str", "bool", "float_or_none", "rgb_or_float".
_SCHEMA = {
    "leds": {
        "count": ("int", True, None),
        "pitch_mm": ("float", True, None),
        "height_mm": ("float", True, None),
        "level": ("int", False, 255),
        "nominal_intensity_w_sr": ("rgb_or_float", False, 0.01),
        "nominal_current_ma": ("float", False, 20.0),
        "disabled": ("list_int", False, []),
        "bar_width_mm": ("float", False, DEFAULT_BAR_WIDTH_MM),
        "bar_thickness_mm": ("float", False, DEFAULT_BAR_THICKNESS_MM),
        "bar_margin_mm": ("float", False, DEFAULT_BAR_MARGIN_MM),
    },
    "gantry": GANTRY_SCHEMA,
    "camera": {
        "width": ("int", True, None),
        "height": ("int", True, None),
        "fov_x_deg": ("float", True, None),
        "elevation_deg": ("float", True, None),
        "azimuth_deg": ("float", True, None),
        "distance_mm": ("float", True, None),
        "target_mm": ("vec3", False, [0.0, 0.0, 0.0]),
        "exposures_s": ("list_float", False, [1.0]),
        "saturation": ("float_or_none", False, None),
        "spp": ("int", False, 1),
        "read_noise": ("float", False, 0.0),
        "shot_noise": ("float", False, 0.0),
        "name": ("str", False, ""),
    },
    "sample": {
        "size_mm": ("vec2", True, None),
        "texels": ("vec2i", True, None),
    },
    "reference": {
        "albedo": ("rgb_or_float", False, 0.99),
    },
}
_TOP = {"format", "version", "name", "cameras", *_SCHEMA}
# Keys added after version 1: left out of the digest while at their default, so a capture
# begun with an older build still resumes.
_ADDED_KEYS = {"leds": ("bar_width_mm", "bar_thickness_mm", "bar_margin_mm"),
               "camera": ("name",), "gantry": GANTRY_ADDED_KEYS}


def _check_value(kind, v):
    """The value converted to its schema type, or a string describing what is wrong."""
    num = (int, float)
    if kind == "bool":
        return v if isinstance(v, bool) else "expected true or false"
    if isinstance(v, bool):
        return "expected a number, got true/false" if kind != "str" else "expected a string"
    if kind == "int":
        return int(v) if isinstance(v, int) else "expected an integer"
    if kind == "float":
        return float(v) if isinstance(v, num) else "expected a number"
    if kind == "float_or_none":
        return None if v is None else (float(v) if isinstance(v, num) else "expected a number or null")
    if kind == "str":
        return v if isinstance(v, str) else "expected a string"
    if kind in ("vec2", "vec3", "vec2i", "list_int", "list_float"):
        n = {"vec2": 2, "vec3": 3, "vec2i": 2}.get(kind)
        if not isinstance(v, list) or (n is not None and len(v) != n):
            return f"expected a list of {n} numbers" if n else "expected a list of numbers"
        want_int = kind in ("vec2i", "list_int")
        if not all(isinstance(x, int if want_int else num) and not isinstance(x, bool) for x in v):
            return "expected a list of integers" if want_int else "expected a list of numbers"
        return [int(x) if want_int else float(x) for x in v]
    if kind == "rgb_or_float":
        if isinstance(v, num):
            return [float(v)] * 3
        if isinstance(v, list) and len(v) == 3 and all(isinstance(x, num) for x in v):
            return [float(x) for x in v]
        return "expected a number or a list of 3 numbers (RGB)"
    raise AssertionError(kind)


def _parse_text(path: Path) -> dict:
    text = path.read_text()
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(path, f"not valid JSON ({e})") from e
    except tomllib.TOMLDecodeError as e:
        raise FormatError(path, f"not valid TOML ({e})") from e


def _parse_section(where, tag: str, schema: dict, given) -> dict:
    """One section (``tag`` names it in errors: "[leds]", "cameras[1]") with defaults."""
    if not isinstance(given, dict):
        raise FormatError(where, f"{tag} must be an object/table")
    bad = sorted(set(given) - set(schema))
    if bad:
        raise FormatError(where, f"{tag} unknown key(s) {', '.join(bad)} "
                                 f"(known: {', '.join(schema)})")
    out = {}
    for key, (kind, required, default) in schema.items():
        if key not in given:
            if required:
                raise FormatError(where, f"{tag} {key} is missing")
            out[key] = copy.deepcopy(default)
            if kind == "rgb_or_float" and not isinstance(default, list):
                out[key] = [float(default)] * 3
            continue
        v = _check_value(kind, given[key])
        if isinstance(v, str) and kind != "str":
            raise FormatError(where, f"{tag} {key}: {v} (got {given[key]!r})")
        out[key] = v
    return out


@dataclass
class RigConfig:
    """A validated rig description; ``data`` holds every section with defaults filled."""

    data: dict
    path: Path | None = None

    # -- loading ------------------------------------------------------------------------
    @classmethod
    def load(cls, path=None) -> "RigConfig":
        """Read and validate a rig file (default: ``scenes/rig.json``)."""
        path = Path(path) if path is not None else DEFAULT_RIG
        if not path.is_file():
            raise FormatError(path, "rig file is missing")
        return cls.from_dict(_parse_text(path), path)

    @classmethod
    def from_dict(cls, raw: dict, path=None) -> "RigConfig":
        """Validate a parsed rig file (``path`` names it in errors); see the module
        docstring for the layout. A ``camera`` table (version 1 or 2) or a ``cameras``
        list (version 2) describes the cameras, never both."""
        where = Path(path) if path is not None else Path("<rig>")
        if not isinstance(raw, dict):
            raise FormatError(where, "a rig file holds one object/table at the top level")
        if raw.get("format") != FORMAT_NAME:
            raise FormatError(where, f"not a rig description (format {raw.get('format')!r}, "
                                     f"expected {FORMAT_NAME!r})")
        version = raw.get("version")
        if isinstance(version, bool) or version not in READ_VERSIONS:
            raise FormatError(where, f"unknown rig file version {version!r} (this build "
                                     f"reads versions {', '.join(map(str, READ_VERSIONS))})")
        unknown = sorted(set(raw) - _TOP)
        if unknown:
            raise FormatError(where, f"unknown section(s) {', '.join(unknown)} "
                                     f"(known: {', '.join(sorted(_TOP))})")
        if "camera" in raw and "cameras" in raw:
            raise FormatError(where, "gives both [camera] and cameras: describe one camera "
                                     "with [camera] or every camera with the cameras list, "
                                     "not both")
        if "cameras" in raw and version < 2:
            raise FormatError(where, "cameras (a list of cameras) needs \"version\": 2")
        data = {"format": FORMAT_NAME, "version": version, "name": str(raw.get("name", ""))}
        for section, schema in _SCHEMA.items():
            if section == "camera" and "cameras" in raw:
                cams = raw["cameras"]
                if not isinstance(cams, list) or not cams:
                    raise FormatError(where, "cameras must be a non-empty list of camera "
                                             "tables")
                data["cameras"] = [_parse_section(where, f"cameras[{k}]", schema, c)
                                   for k, c in enumerate(cams)]
                continue
            data[section] = _parse_section(where, f"[{section}]", schema, raw.get(section, {}))
        cfg = cls(data, Path(path) if path is not None else None)
        cfg.validate(where)
        return cfg

    def _camera_tags(self) -> list[str]:
        return ["[camera]"] if "camera" in self.data else \
            [f"cameras[{k}]" for k in range(len(self.data["cameras"]))]

    def validate(self, where) -> None:
        """Physical sanity of the description; errors name the file, the key and the fix."""
        def fail(msg):
            raise FormatError(where, msg)

        L, G, S = (self.data[k] for k in ("leds", "gantry", "sample"))
        if L["count"] < 1:
            fail(f"[leds] count must be at least 1 (got {L['count']})")
        if L["pitch_mm"] <= 0:
            fail(f"[leds] pitch_mm must be positive (got {L['pitch_mm']})")
        if L["height_mm"] <= 0:
            fail(f"[leds] height_mm must be positive: the LEDs must be above the sample "
                 f"(got {L['height_mm']})")
        if not 1 <= L["level"] <= 255:
            fail(f"[leds] level must be in 1..255 (got {L['level']})")
        if min(L["nominal_intensity_w_sr"]) <= 0:
            fail("[leds] nominal_intensity_w_sr must be positive")
        if L["nominal_current_ma"] <= 0:
            fail("[leds] nominal_current_ma must be positive")
        for n in L["disabled"]:
            if not 0 <= n < L["count"]:
                fail(f"[leds] disabled LED {n} is not in 0..{L['count'] - 1}")
        if len(set(L["disabled"])) >= L["count"]:
            fail("[leds] every LED is disabled")
        for k in ("bar_width_mm", "bar_thickness_mm", "bar_margin_mm"):
            if L[k] < 0:
                fail(f"[leds] {k} must be >= 0 (got {L[k]}; 0 bar_width_mm: no occlusion test)")
        validate_gantry(fail, G)
        if min(S["size_mm"]) <= 0:
            fail(f"[sample] size_mm must be positive (got {S['size_mm']})")
        if min(S["texels"]) < 1:
            fail(f"[sample] texels must be positive (got {S['texels']})")
        if min(self.data["reference"]["albedo"]) <= 0 or max(self.data["reference"]["albedo"]) > 1:
            fail("[reference] albedo must be in (0, 1]")
        names = [c["name"] for c in self.camera_cfgs if c["name"]]
        if len(set(names)) != len(names):
            fail(f"cameras: camera names must be unique (got {names})")
        for index, (tag, C) in enumerate(zip(self._camera_tags(), self.camera_cfgs)):
            self._validate_camera(fail, tag, C, self.camera(index), S)

    @staticmethod
    def _validate_camera(fail, tag, C, cam, S) -> None:
        if C["width"] < 1 or C["height"] < 1:
            fail(f"{tag} width and height must be positive (got {C['width']} x {C['height']})")
        if not 0 < C["fov_x_deg"] < 170:
            fail(f"{tag} fov_x_deg must be in (0, 170) (got {C['fov_x_deg']})")
        if not 0 < C["elevation_deg"] < 90:
            fail(f"{tag} elevation_deg must be in (0, 90) (got {C['elevation_deg']})")
        if 90 - C["elevation_deg"] < MIN_OBLIQUE_DEG:
            fail(f"{tag} elevation_deg: the camera looks almost straight down (elevation "
                 f"{C['elevation_deg']}°): docs/method.md §4 needs an oblique view, at least "
                 f"{MIN_OBLIQUE_DEG}° from the normal")
        if C["distance_mm"] <= 0:
            fail(f"{tag} distance_mm must be positive")
        if not C["exposures_s"] or min(C["exposures_s"]) <= 0:
            fail(f"{tag} exposures_s must be a non-empty list of positive times")
        if C["saturation"] is not None and C["saturation"] <= 0:
            fail(f"{tag} saturation must be positive (or null for none)")
        if C["spp"] < 1:
            fail(f"{tag} spp must be at least 1")
        if C["read_noise"] < 0 or C["shot_noise"] < 0:
            fail(f"{tag} read_noise and shot_noise must be >= 0")
        # The camera must see the whole sample (else some texels get no samples at all).
        corners = np.array([[sx, sy, 0.0] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5)])
        corners[:, :2] *= np.asarray(S["size_mm"]) * 1e-3
        depth = (corners @ cam.rotation.T + cam.translation)[:, 2]
        px = cam.project(corners)
        if np.any(depth <= 0) or np.any(px < 0) or np.any(px[:, 0] > C["width"]) \
                or np.any(px[:, 1] > C["height"]):
            fail(f"{tag} the sample does not fit in the image (a corner projects to "
                 f"{np.round(px, 1).tolist()} in a {C['width']} x {C['height']} image): "
                 "widen fov_x_deg or move the camera back")

    # -- derived quantities ---------------------------------------------------------------
    @property
    def leds(self) -> dict:
        return self.data["leds"]

    @property
    def gantry(self) -> dict:
        return self.data["gantry"]

    @property
    def camera_cfgs(self) -> list[dict]:
        """Every camera's table (validated, defaults filled), the primary one first."""
        return self.data["cameras"] if "cameras" in self.data else [self.data["camera"]]

    @property
    def camera_cfg(self) -> dict:
        """The primary camera's table."""
        return self.camera_cfgs[0]

    @property
    def n_cameras(self) -> int:
        return len(self.camera_cfgs)

    @property
    def led_count(self) -> int:
        return self.leds["count"]

    def active_leds(self) -> list[int]:
        return [n for n in range(self.led_count) if n not in set(self.leds["disabled"])]

    def led_offset_mm(self, led) -> np.ndarray:
        """Position of LED ``led`` along the bar (world y), mm."""
        return (np.asarray(led, dtype=np.float64) - 0.5 * (self.led_count - 1)) * self.leds["pitch_mm"]

    def light_position(self, gantry_mm, led) -> np.ndarray:
        """P_q in world metres from the *reported* gantry position and the LED index."""
        gantry_mm, led = np.broadcast_arrays(np.asarray(gantry_mm, np.float64), np.asarray(led))
        x = self.gantry["origin_world_mm"] + gantry_mm
        y = self.led_offset_mm(led)
        z = np.full_like(x, self.leds["height_mm"])
        return np.stack([x, y, z], axis=-1) * 1e-3

    def nominal_intensity(self, level: int | None = None) -> np.ndarray:
        """Radiant intensity (RGB, W/sr) of an LED at ``level`` before calibration."""
        level = self.leds["level"] if level is None else level
        return np.asarray(self.leds["nominal_intensity_w_sr"]) * (level / 255.0)

    def camera(self, index: int = 0) -> Camera:
        """Camera ``index`` (default: the primary one) as a pinhole camera: on a sphere
        of radius distance_mm about target_mm, at the given elevation above the sample
        plane and azimuth from +x (docs/method.md §4)."""
        C = self.camera_cfgs[index]
        el, az = math.radians(C["elevation_deg"]), math.radians(C["azimuth_deg"])
        target = np.asarray(C["target_mm"]) * 1e-3
        d = C["distance_mm"] * 1e-3
        origin = target + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                        math.sin(el)])
        sat = float("inf") if C["saturation"] is None else C["saturation"]
        cam = Camera.look_at(origin, target, [0.0, 0.0, 1.0], C["fov_x_deg"], C["width"],
                             C["height"], saturation=sat)
        cam.name = C["name"]
        return cam

    def cameras(self) -> list[Camera]:
        """Every camera of the rig, the primary one (:meth:`camera`) first."""
        return [self.camera(k) for k in range(self.n_cameras)]

    def sample(self) -> Sample:
        S = self.data["sample"]
        return Sample((S["size_mm"][0] * 1e-3, S["size_mm"][1] * 1e-3), tuple(S["texels"]))

    def gantry_positions(self) -> np.ndarray:
        """Commanded gantry positions (mm) from start to stop in steps of step_mm; the last
        step is shortened so that stop is always included."""
        G = self.gantry
        a, b, s = G["start_mm"], G["stop_mm"], G["step_mm"]
        n = int(math.floor(abs(b - a) / s + 1e-9))
        pos = a + np.sign(b - a) * s * np.arange(n + 1) if b != a else np.array([a])
        if abs(pos[-1] - b) > 1e-9:
            pos = np.append(pos, b)
        return np.round(pos, 6)

    def to_json(self) -> dict:
        return copy.deepcopy(self.data)

    def digest(self) -> str:
        """A short hash of the description (a resumed capture must use the same rig).
        Keys added after version 1 count only when they differ from their default, so
        a version-1 description hashes as it always did."""
        d = copy.deepcopy(self.data)
        for section, keys in _ADDED_KEYS.items():
            tables = d.get("cameras", []) if section == "camera" else []
            tables += [d[section]] if section in d else []
            for t in tables:
                for k in keys:
                    if k in t and t[k] == _SCHEMA[section][k][2]:
                        del t[k]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, **sections) -> "RigConfig":
        """A copy with some keys replaced, validated again: e.g.
        ``with_overrides(camera={"width": 64})`` (every camera) or
        ``with_overrides(cameras=[{}, {"elevation_deg": 75}])`` (camera by camera; an
        entry beyond the existing cameras starts as a copy of the primary one, so this
        turns a one-camera rig into a two-camera one)."""
        d = copy.deepcopy(self.data)
        for section, values in sections.items():
            if section == "cameras":
                old = _replace_cameras(d, values)
                d["cameras"] += old[len(values):]
            elif section == "camera" and "cameras" in d:
                for c in d["cameras"]:
                    c.update(values)
            else:
                d.setdefault(section, {}).update(values)
        return RigConfig.from_dict(d, self.path)

    def with_cameras(self, tables) -> "RigConfig":
        """A copy with exactly ``len(tables)`` cameras: table k updates the rig's camera k
        (a table beyond the rig's cameras starts as a copy of the primary one), and the
        rig's cameras beyond the list are dropped."""
        d = copy.deepcopy(self.data)
        _replace_cameras(d, tables)
        return RigConfig.from_dict(d, self.path)


def _replace_cameras(d: dict, tables) -> list[dict]:
    """Rig file dict ``d`` (version 2) with cameras ``tables`` (:meth:`RigConfig.with_cameras`);
    returns the old camera tables."""
    old = d.pop("cameras", None) or [d.pop("camera")]
    d["cameras"] = [dict(old[k] if k < len(old) else old[0], **v) for k, v in enumerate(tables)]
    d["version"] = max(d["version"], 2)
    return old
