"""A capture run: plan → gantry, LEDs, camera → capture folder (docs/method.md §4).

The capture folder (microfacet.capture) gets

    img_NNNNN_sSSS_ledLL_eB.exr   one linear HDR image per plan entry, written atomically
                                  (temporary name + os.replace) with its metadata in the
                                  EXR header (led, gantry_mm, light_position, exposure_s);
                                  img_NNNNN_sSSS_ledLL_cC_eB.exr with several cameras
                                  (C: the camera, also in the header)
    journal.jsonl                 append-only: a header line, then one line per finished
                                  image (flushed and fsync'ed after the image is in place)
    manifest.json                 rewritten atomically every few seconds and at the end

Resuming replays the journal: an image counts as done when its journal line exists and
its file reads back finite; everything else is taken (again). An image written but not
yet journalled is simply overwritten, so nothing is lost or duplicated. The manifest
lists images in plan order whatever the order they were taken in, so an interrupted
and resumed capture equals an uninterrupted one.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from microfacet.capture import CaptureImage, Manifest, radiance
from microfacet.errors import FormatError
from microfacet.exr import read_channel, write_exr

from .config import RigConfig
from .plan import PlanEntry, make_plan, plan_digest

JOURNAL = "journal.jsonl"
JOURNAL_FORMAT = "microfacet-capture-journal"


class CaptureExists(Exception):
    """The output folder already holds a capture and --resume was not given."""


class Journal:
    """The append-only record of finished images."""

    def __init__(self, path: Path):
        self.path = path
        self._f = None

    def read(self) -> tuple[dict | None, dict[int, dict]]:
        if not self.path.exists():
            return None, {}
        lines = self.path.read_text().split("\n")
        header, done = None, {}
        for k, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if k >= len(lines) - 2:       # a torn last line: the write never finished
                    break
                raise FormatError(self.path, f"line {k + 1} is not valid JSON")
            if header is None:
                if rec.get("journal") != JOURNAL_FORMAT:
                    raise FormatError(self.path, "not a capture journal (first line)")
                header = rec
                continue
            try:
                done[int(rec["index"])] = rec["image"]
            except (KeyError, TypeError, ValueError):
                raise FormatError(self.path, f"line {k + 1}: expected an index and an image")
        return header, done

    def open(self, header: dict | None) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._f = open(self.path, "a")
        if new:
            self.append(header)
        elif self.path.read_bytes()[-1:] != b"\n":
            self._f.write("\n")       # end a torn line so the next record stands alone

    def append(self, rec: dict) -> None:
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def image_is_good(path: Path, shape) -> bool:
    try:
        a = read_channel(path, "RGB", shape)
    except FormatError:
        return False
    return bool(np.all(np.isfinite(a)))


class CaptureSession:
    """Runs a rig's plan into a capture folder; see the module docstring.

    ``camera`` is one camera backend (:mod:`rig.camera`) or a list of them, one per camera
    of the rig in its order; each image is taken by the backend of its plan entry's
    camera. ``backend`` is the primary camera's backend.
    """

    def __init__(self, out, rig: RigConfig, camera, gantry, leds, material: str = "",
                 led_intensity: np.ndarray | None = None, calibration: dict | None = None,
                 ports: dict | None = None, progress: bool = True, checkpoint_s: float = 5.0,
                 on_image=None):
        self.out = Path(out)
        self.rig = rig
        self.backends = list(camera) if isinstance(camera, (list, tuple)) else [camera]
        if len(self.backends) != rig.n_cameras:
            raise ValueError(f"the rig has {rig.n_cameras} camera(s) but {len(self.backends)} "
                             "camera backend(s) were given")
        self.backend = self.backends[0]
        self.gantry = gantry
        self.leds = leds
        self.material = str(material)
        self.level = rig.leds["level"]
        # LED intensities at level 255 (calibrated, or the rig file's nominal value).
        self.led_intensity = (np.tile(rig.nominal_intensity(255), (rig.led_count, 1))
                              if led_intensity is None else np.asarray(led_intensity, float))
        self.calibration = calibration or {"source": "nominal intensities from the rig file"}
        self.ports = ports or {}
        self.progress = progress
        self.checkpoint_s = checkpoint_s
        self.on_image = on_image
        self.plan = make_plan(rig)
        self.journal = Journal(self.out / JOURNAL)
        self.done: dict[int, dict] = {}
        self.started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    # -- the folder -------------------------------------------------------------------
    def header(self) -> dict:
        return {"journal": JOURNAL_FORMAT, "version": 1, "rig_digest": self.rig.digest(),
                "plan_digest": plan_digest(self.plan), "material": self.material,
                "planned": len(self.plan)}

    def prepare(self, resume: bool) -> None:
        """Create the folder, or pick up where an earlier run stopped."""
        self.out.mkdir(parents=True, exist_ok=True)
        header, done = self.journal.read()
        if header is None and (self.out / "manifest.json").exists():
            raise CaptureExists(f"{self.out} holds a capture without a journal; "
                                "choose another folder")
        if header is not None and not resume:
            raise CaptureExists(f"{self.out} already holds a capture ({len(done)} of "
                                f"{header.get('planned', '?')} images); pass --resume to "
                                "continue it, or choose another folder")
        if header is not None:
            mine = self.header()
            for key, what in (("rig_digest", "rig description"), ("plan_digest", "capture plan"),
                              ("material", "material")):
                if header.get(key) != mine[key]:
                    raise FormatError(self.journal.path,
                                      f"was captured with a different {what} "
                                      f"({header.get(key)!r}, now {mine[key]!r}); resume it "
                                      "with the original settings, or capture into a new folder")
        shapes = [(b.camera.height, b.camera.width, 3) for b in self.backends]
        by_index = {e.index: e for e in self.plan}
        self.done = {i: im for i, im in done.items() if i in by_index and
                     im.get("file") == by_index[i].file and
                     image_is_good(self.out / im["file"], shapes[by_index[i].camera])}
        # Temporary files of writes a killed run never finished (microfacet.exr.atomic_path).
        for junk in list(self.out.glob(".img_*.tmp")) + list(self.out.glob(".manifest.json.*.tmp")):
            junk.unlink(missing_ok=True)
        self.journal.open(self.header())

    def manifest(self) -> Manifest:
        images = [CaptureImage(**self.done[i]) for i in sorted(self.done)]
        rig = self.rig.to_json()
        rig["plan"] = [e.to_json() for e in self.plan]
        rig["plan_digest"] = plan_digest(self.plan)
        rig["ports"] = self.ports
        rig["recoveries"] = list(getattr(self.gantry, "recoveries", [])) + \
            list(getattr(self.leds, "recoveries", []))
        complete = len(self.done) == len(self.plan)
        prov = {"software": "microfacet-synthesis rig", "material": self.material,
                "camera_backend": (self.backend.describe() if len(self.backends) == 1 else
                                   [b.describe() for b in self.backends]),
                "started": self.started,
                "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "planned": len(self.plan), "captured": len(self.done), "complete": complete}
        return Manifest(cameras=[b.camera for b in self.backends], sample=self.rig.sample(),
                        images=images, calibration=self.calibration, rig=rig, provenance=prov)

    # -- one image ---------------------------------------------------------------------------
    def take(self, e: PlanEntry, gantry_mm: float) -> dict:
        self.leds.light(e.led, self.level)
        img = self.backends[e.camera].capture(e.exposure_s, seed=e.index)
        P = self.rig.light_position(gantry_mm, e.led)
        L = self.led_intensity[e.led] * (self.level / 255.0)
        rec = CaptureImage(e.file, e.led, gantry_mm, P, L, e.exposure_s, e.camera)
        header = {"led": str(e.led), "gantry_mm": f"{gantry_mm:.4f}",
                  "light_position_m": " ".join(f"{v:.6f}" for v in P),
                  "exposure_s": f"{e.exposure_s:g}", "plan_index": str(e.index)}
        if len(self.backends) > 1:
            header["camera"] = str(e.camera)
        write_exr(self.out / e.file, {"RGB": img}, header=header)
        return rec.to_json()

    def run(self, resume: bool = False) -> Manifest:
        self.prepare(resume)
        todo = [e for e in self.plan if e.index not in self.done]
        bar = tqdm(total=len(self.plan), initial=len(self.done), unit="img", desc="capture",
                   disable=not self.progress, dynamic_ncols=True)
        last_save = time.monotonic()
        try:
            if todo:
                self.gantry.connect()
                self.leds.connect()
            here = None
            for e in todo:
                if here is None or e.gantry_mm != here[0]:
                    here = (e.gantry_mm, self.gantry.move_to(e.gantry_mm))
                rec = self.take(e, here[1])
                self.journal.append({"index": e.index, "image": rec})
                self.done[e.index] = rec
                bar.update(1)
                bar.set_postfix_str(f"X={here[1]:.1f} mm LED {e.led}"
                                    + (f" cam {e.camera}" if len(self.backends) > 1 else ""),
                                    refresh=False)
                if self.on_image is not None:
                    self.on_image(e)
                if time.monotonic() - last_save > self.checkpoint_s:
                    self.manifest().save(self.out)
                    last_save = time.monotonic()
        finally:
            bar.close()
            try:
                if todo:
                    self.leds.off()
            except Exception:
                pass      # the original problem matters more than the clean-up
            self.gantry.close()
            self.leds.close()
            self.journal.close()
            self.manifest().save(self.out)
        return check_capture(self.out)


def check_capture(folder) -> Manifest:
    """The final integrity check: every planned image listed once, present, readable,
    of its own camera's size and finite. Returns the manifest; raises FormatError naming
    the first bad file (and how many are bad)."""
    folder = Path(folder)
    m = Manifest.load(folder)
    plan = m.rig.get("plan")
    if not isinstance(plan, list):
        raise FormatError(folder / "manifest.json", "has no capture plan (rig.plan)")
    listed = {im.file: im for im in m.images}
    missing = [p["file"] for p in plan if p["file"] not in listed]
    extra = sorted(set(listed) - {p["file"] for p in plan})
    if extra:
        raise FormatError(folder / "manifest.json", f"lists {len(extra)} image(s) not in the "
                                                    f"plan, e.g. {extra[0]}")
    if missing:
        raise FormatError(folder / "manifest.json",
                          f"{len(missing)} of {len(plan)} planned images are missing (first: "
                          f"{missing[0]}); run the capture again with --resume")
    wrong = [p["file"] for p in plan if listed[p["file"]].camera != p.get("camera", 0)]
    if wrong:
        raise FormatError(folder / "manifest.json", f"{len(wrong)} image(s) name another camera "
                                                    f"than the plan's, e.g. {wrong[0]}")
    shapes = [(c.height, c.width, 3) for c in m.cameras]
    bad = []
    for im in m.images:
        a = read_channel(folder / im.file, "RGB", shapes[im.camera])
        if not np.all(np.isfinite(a)):
            bad.append(im.file)
    if bad:
        raise FormatError(folder / bad[0], f"holds NaN or Inf ({len(bad)} bad image(s) in all)")
    return m


def apply_calibration(folder, calibration: dict, led_count: int, level: int) -> Manifest:
    """Record a calibration in a capture's manifest and set every image's intensity."""
    from .calibration import intensities_from_calibration
    folder = Path(folder)
    m = Manifest.load(folder)
    L, missing = intensities_from_calibration(calibration, led_count)
    used = sorted({im.led for im in m.images})
    lacking = [n for n in used if n in missing]
    if lacking:
        raise FormatError(folder / "manifest.json", f"the calibration has no intensity for "
                                                    f"LED(s) {lacking}")
    for im in m.images:
        im.intensity = L[im.led] * (level / 255.0)
    m.calibration = calibration
    m.save(folder)
    return m


__all__ = ["CaptureSession", "CaptureExists", "check_capture", "apply_calibration", "radiance"]
