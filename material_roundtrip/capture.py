"""The round trip's capture: the rig's light positions, split into the lights the fit
sees and held-out ones, and the fit's images simulated in closed form (numpy, exact,
:mod:`microfacet.reference`) or with Mitsuba through the rig's simulated camera. A
finished capture of the same inputs is reused."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from microfacet.capture import CaptureImage, Manifest
from microfacet.errors import FormatError

from .config import RoundTripConfig
from .ground_truth import GroundTruth


def rig_manifest(config: RoundTripConfig, texels=None) -> Manifest:
    """Every light position of the rig's plan (no images yet), from the rig file, seen
    by every camera of the rig (each image names its camera); ``config.cameras``, when
    given, replaces the rig's cameras (:func:`with_cameras`)."""
    import copy

    from rig.config import RigConfig
    from rig.plan import make_plan

    rig = RigConfig.load(config.rig)
    over = copy.deepcopy(dict(config.rig_overrides))
    if texels is not None:
        over.setdefault("sample", {})["texels"] = list(texels)
    if over:
        rig = rig.with_overrides(**over)
    if config.cameras is not None:
        rig = with_cameras(rig, config.cameras)
    images = [CaptureImage(file=e.file, led=e.led, gantry_mm=e.gantry_mm,
                           light_position=rig.light_position(e.gantry_mm, e.led),
                           intensity=rig.nominal_intensity(), exposure_s=e.exposure_s,
                           camera=e.camera)
              for e in make_plan(rig)]
    return Manifest(cameras=rig.cameras(), sample=rig.sample(), images=images, rig=rig.to_json(),
                    provenance={"source": "material_roundtrip.capture.rig_manifest"})


def _check_camera_tables(cameras) -> list[dict]:
    if not isinstance(cameras, (list, tuple)) or not cameras \
            or not all(isinstance(c, dict) for c in cameras):
        raise ValueError(f"cameras must be a non-empty list of camera tables (dicts), got {cameras!r}")
    return [dict(c) for c in cameras]


def with_cameras(rig, cameras):
    """``rig`` with its cameras replaced by ``cameras`` (tables as the rig file's
    ``cameras`` list; :meth:`rig.config.RigConfig.with_cameras`), checked first."""
    return rig.with_cameras(_check_camera_tables(cameras))


#: The keys a camera table of the reference geometry may have (it frames the sample itself).
REFERENCE_CAMERA_KEYS = ("elevation_deg", "azimuth_deg", "distance_mm", "name")


def reference_manifest(texels=None, cameras=None) -> Manifest:
    """The fitter's reference geometry (:func:`microfacet.reference.test_manifest`: a 1 cm
    sample under a 20 × 20 grid of lights 4 cm above it, camera 200 mm away at 45°
    elevation, azimuth −90°). ``cameras``: one table per camera, each giving any of
    REFERENCE_CAMERA_KEYS (the rest as the default camera; each camera frames the sample
    with about 4 pixels per texel); with several, every light is seen by every camera
    (image files ``..._cK.exr``, the cameras in turn at each light, as the rig's plan)."""
    from microfacet.reference import test_manifest

    texels = tuple(texels or (8, 8))
    if cameras is None:
        return test_manifest(texels=texels, lights=(20, 20))
    parts = []
    for k, c in enumerate(_check_camera_tables(cameras)):
        bad = sorted(set(c) - set(REFERENCE_CAMERA_KEYS))
        if bad:
            raise ValueError(f"cameras[{k}]: the reference geometry's cameras take only "
                             f"{', '.join(REFERENCE_CAMERA_KEYS)} (got {', '.join(bad)}); "
                             "use geometry='rig' for full camera tables")
        m = test_manifest(texels=texels, lights=(20, 20),
                          camera_theta_deg=90.0 - float(c.get("elevation_deg", 45.0)),
                          camera_phi_deg=float(c.get("azimuth_deg", -90.0)),
                          camera_distance_m=1e-3 * float(c.get("distance_mm", 200.0)))
        m.camera.name = str(c.get("name", ""))
        parts.append(m)
    if len(parts) == 1:
        return parts[0]
    images = [CaptureImage(im.file.replace(".exr", f"_c{k}.exr"), im.led, im.gantry_mm,
                           im.light_position, im.intensity, im.exposure_s, k)
              for q in range(len(parts[0].images)) for k, im in enumerate(p.images[q] for p in parts)]
    return Manifest(cameras=[p.camera for p in parts], sample=parts[0].sample, images=images,
                    rig=dict(parts[0].rig, cameras=len(parts)), provenance=dict(parts[0].provenance))


def capture_manifest(config: RoundTripConfig, texels=None) -> Manifest:
    """The capture geometry: the rig's (``geometry="rig"``, :func:`rig_manifest`) or the
    fitter's reference geometry (``"reference"``: :func:`reference_manifest`, a 1 cm
    sample under a 20 × 20 grid of lights 4 cm above it, camera at 45°); either with
    ``config.cameras`` instead of its own cameras when given."""
    if config.geometry == "rig":
        return rig_manifest(config, texels)
    if config.geometry == "reference":
        return reference_manifest(texels, config.cameras)
    raise ValueError(f"unknown capture geometry {config.geometry!r} (rig or reference)")


def light_positions(manifest: Manifest) -> np.ndarray:
    """Per image, the index of its light position (numbered in order of first
    appearance): the images of one light by every camera (and every exposure) share it."""
    seen: dict = {}
    return np.array([seen.setdefault(tuple(im.light_position.tolist()), len(seen))
                     for im in manifest.images], dtype=np.int64)


def split_lights(manifest: Manifest, every: int) -> tuple[Manifest, Manifest]:
    """(fit, held-out): every ``every``-th light position (offset to the middle; in order
    of first appearance, :func:`light_positions`) is held out, for every camera: all the
    images of a held-out light, whichever camera took them, are held out. With one
    camera and one exposure per light this is every ``every``-th image. Both keep every
    camera of ``manifest``."""
    if every < 2:
        raise ValueError(f"heldout_every must be at least 2, got {every}")
    off = every // 2
    held_out = light_positions(manifest) % every == off
    held = [im for im, h in zip(manifest.images, held_out) if h]
    fit = [im for im, h in zip(manifest.images, held_out) if not h]

    def sub(ims):
        return Manifest(cameras=list(manifest.cameras), sample=manifest.sample, images=list(ims),
                        calibration=dict(manifest.calibration), rig=dict(manifest.rig),
                        provenance=dict(manifest.provenance))
    return sub(fit), sub(held)


def closed_form_capture(folder, manifest: Manifest, gt: GroundTruth, noise: float = 0.0,
                        seed: int = 0, chunk_pixels: int = 1 << 21) -> Path:
    """Write an ideal capture of ``gt`` (no rendering: the exact model of docs/method.md §5.1,
    :func:`microfacet.reference.write_reference_capture`, each image from its own
    camera); Mitsuba BSDFs are evaluated with Mitsuba at the same pixel-centre rays."""
    from microfacet.reference import write_reference_capture

    if gt.material is not None:
        return write_reference_capture(folder, manifest, gt.material, noise=noise, seed=seed)
    return write_reference_capture(folder, manifest, noise=noise, seed=seed, brdf_fn=gt.brdf,
                                   provenance={"source": "material_roundtrip.capture.closed_form_capture",
                                               "ground_truth": gt.source},
                                   chunk_pixels=chunk_pixels)


def mitsuba_capture(folder, manifest: Manifest, gt: GroundTruth, config: RoundTripConfig) -> Path:
    """Simulate the capture with Mitsuba through the rig's simulated cameras (each image
    through its own camera)."""
    import mitsuba_plugin  # noqa: F401  (the variant and tabulated_microfacet)
    try:
        from rig.simulate import simulate_capture
    except ImportError as e:
        raise RuntimeError("the rig's Mitsuba capture (rig.simulate) is not available; "
                           "use --capture closed-form") from e
    return simulate_capture(folder, manifest, gt.bsdf_dict(), progress=config.progress)


def capture_key(gt: GroundTruth, manifest: Manifest, config: RoundTripConfig) -> str:
    """Fingerprint of what a capture depends on: the ground truth, the lights, every
    camera and the simulation settings (a one-camera key is that of older builds)."""
    import hashlib

    h = hashlib.sha256()
    if gt.material is not None:
        for a in (gt.material.ndf, gt.material.ndf_index, gt.material.rotation, gt.material.ks,
                  gt.material.eta, gt.material.albedo):
            h.update(np.ascontiguousarray(a).tobytes())
    else:
        h.update(repr(gt.mitsuba if isinstance(gt.mitsuba, dict) else gt.source).encode())
    cams = manifest.camera.to_json() if manifest.n_cameras == 1 else [c.to_json() for c in manifest.cameras]
    h.update(json.dumps([cams, [im.to_json() for im in manifest.images],
                         list(manifest.sample.texels), list(manifest.sample.size),
                         config.capture, config.noise, config.seed], sort_keys=True).encode())
    return h.hexdigest()[:16]


def _prepare_capture_folder(folder: Path, key: str) -> bool:
    """True if ``folder`` holds a finished capture with this key (reuse it); a capture
    made from anything else is removed, so no stale image is ever mixed in."""
    import shutil

    try:
        old = Manifest.load(folder)
    except FormatError:
        old = None
    if old is not None and old.provenance.get("roundtrip_key") == key:
        return all((folder / im.file).is_file() for im in old.images)
    marker = folder / ".roundtrip_key"
    if folder.exists() and not (marker.is_file() and marker.read_text() == key):
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    marker.write_text(key)      # an interrupted capture with this key may resume
    return False


def simulate_capture(folder: Path, manifest: Manifest, gt: GroundTruth, config: RoundTripConfig) -> Path:
    """The capture of ``gt`` under the lights of ``manifest`` in ``folder`` as ``config``
    says (``capture``: "mitsuba" or "closed-form"), unless a finished one of the same
    inputs is there already."""
    key = capture_key(gt, manifest, config)
    manifest.provenance["roundtrip_key"] = key
    if _prepare_capture_folder(folder, key):
        return folder
    if config.capture == "mitsuba":
        if config.noise > 0:
            raise ValueError("sensor noise is simulated by the closed-form capture only "
                             "(use capture='closed-form' with noise)")
        return mitsuba_capture(folder, manifest, gt, config)
    if config.capture == "closed-form":
        return closed_form_capture(folder, manifest, gt, config.noise, config.seed)
    raise ValueError(f"unknown capture mode {config.capture!r}")
