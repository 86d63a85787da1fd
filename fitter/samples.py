"""From a capture folder to per-texel BRDF samples (docs/method.md §5, step 1).

The sample is planar, so every image is rectified onto the texel grid by the camera's
pinhole projection (:meth:`microfacet.capture.Camera.project`; on the plane z = 0 it is
the homography H = K [r₁ r₂ t]): each texel centre X is mapped to its continuous pixel
position and the image is sampled there bilinearly (pixel centres at (col + ½, row + ½),
capture.py). The radiance I_q(X) becomes a BRDF sample

    ρ_q(X) = I_q(X) · ||P_q − X||² / (L_q (n·i_q))      (microfacet.radiometry)

with i_q, o the unit directions from X to the light and to the camera.

Exclusions are never silent. :func:`extract_samples` drops, and lists in
``TexelSamples.exclusions``:

- ``missing``: image files listed in the manifest that do not exist;
- ``corrupt``: files that are not readable EXRs, lack an RGB channel, or have the
  wrong size (file → reason);
- ``nonfinite``: per image, the number of texels whose bilinear taps hold NaN or Inf;
- ``saturated``: per image, the number of texels with a tap at or above the camera's
  saturation level (the true value is unknown, so the sample is dropped);
- ``outside``: texels whose footprint is not fully inside the image (all samples);
- ``occluded``: per image, the number of texels (inside the image) whose line of sight
  to the image's camera crosses the LED bar (:mod:`microfacet.occlusion`: geometry
  only, from the manifest's light positions, cameras and ``rig.leds``).

A capture with several cameras is read one camera at a time (``camera=k``: that
camera's images, with its own view directions); the joint fit of all cameras is not
implemented yet.

A dropped sample has ``valid = False``. If fewer than ``min_image_fraction`` of the
images are usable (or any is unusable with ``strict=True``) a
:class:`~microfacet.errors.FormatError` naming the files is raised instead.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microfacet.capture import Camera, Manifest
from microfacet.errors import FormatError
from microfacet.exr import read_channel
from microfacet.occlusion import occluded
from microfacet.radiometry import brdf_from_radiance, light_directions, view_directions


@dataclass
class TexelSamples:
    """BRDF samples of N texels under Q lights, in the texel frame (= world frame).

    ``wi`` (Q, N, 3) towards the lights; ``wo`` towards the camera: (N, 3) when one
    camera took every sample, (Q, N, 3) when each sample has its own (several cameras,
    :func:`join_samples`); ``rho`` (Q, N, 3) BRDF values, ``valid`` (Q, N) which samples
    may be used; ``camera`` (Q,) the camera of each sample (None: one camera).
    """

    rows: np.ndarray
    cols: np.ndarray
    wi: np.ndarray
    wo: np.ndarray
    rho: np.ndarray
    valid: np.ndarray
    exclusions: dict = field(default_factory=dict)
    camera: np.ndarray | None = None

    @property
    def n_texels(self) -> int:
        return len(self.rows)

    @property
    def n_lights(self) -> int:
        return self.wi.shape[0]

    def subset(self, sel) -> "TexelSamples":
        """The samples of texels ``sel`` (a slice or index array)."""
        wo = self.wo[sel] if self.wo.ndim == 2 else self.wo[:, sel]
        return TexelSamples(self.rows[sel], self.cols[sel], self.wi[:, sel], wo,
                            self.rho[:, sel], self.valid[:, sel], self.exclusions, self.camera)


def several_cameras(camera) -> bool:
    """Whether samples with cameras ``camera`` (Q,) (None: one camera) span several."""
    return camera is not None and len(np.unique(camera)) > 1


def join_samples(parts: list[TexelSamples]) -> TexelSamples:
    """The samples of the same texels from several cameras as one set: the lights of each
    part one after the other, every sample with its own view direction (Q, N, 3)."""
    if len(parts) == 1:
        return parts[0]
    wo = np.concatenate([np.broadcast_to(p.wo, p.wi.shape) if p.wo.ndim == 2 else p.wo for p in parts])
    exclusions = parts[0].exclusions
    for p in parts[1:]:
        exclusions = merge_exclusions(exclusions, p.exclusions)
    camera = np.concatenate([np.full(p.n_lights, k) for k, p in enumerate(parts)])
    return TexelSamples(parts[0].rows, parts[0].cols, np.concatenate([p.wi for p in parts]), wo,
                        np.concatenate([p.rho for p in parts]), np.concatenate([p.valid for p in parts]),
                        exclusions, camera)


def texel_indices(manifest: Manifest, texels=None) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the selected texels. ``texels``: None (all, row-major), a slice or
    array of flat row-major indices, or a (rows, cols) pair."""
    w, h = manifest.sample.texels
    if isinstance(texels, tuple) and len(texels) == 2:
        rows, cols = (np.asarray(a, dtype=np.int64).ravel() for a in texels)
        return rows, cols
    flat = np.arange(w * h)
    flat = flat if texels is None else flat[texels]
    return flat // w, flat % w


def camera_manifest(manifest: Manifest, camera: int | None = None) -> Manifest:
    """The single-camera manifest of camera ``camera`` (``None``: the manifest itself,
    which must then have one camera)."""
    n = manifest.n_cameras
    if camera is None:
        if n > 1:
            raise ValueError(f"the capture has {n} cameras: pass camera=k (0..{n - 1}) for one "
                             "camera's manifest")
        return manifest
    if isinstance(camera, bool) or not isinstance(camera, (int, np.integer)) or not 0 <= camera < n:
        raise ValueError(f"camera must be an index in 0..{n - 1} (got {camera!r})")
    return manifest if n == 1 else manifest.for_camera(int(camera))


def texel_geometry(manifest: Manifest, rows, cols):
    """Texel centres X (N, 3), light directions i_q (Q, N, 3), squared light distances
    (Q, N) and view directions o (N, 3) of a single-camera manifest."""
    if manifest.n_cameras > 1:
        raise ValueError("texel_geometry needs a single-camera manifest "
                         "(fitter.samples.camera_manifest)")
    x = manifest.sample.texel_positions()[rows, cols]
    lights = np.stack([im.light_position for im in manifest.images])
    wi, dist2 = light_directions(lights, x)
    return x, wi, dist2, view_directions(manifest.camera.position, x)


def bilinear_taps(camera: Camera, uv):
    """Integer pixel indices (N, 4) × 2 and weights (N, 4) of the bilinear footprint of
    each position, and which positions have their whole footprint inside the image."""
    fx = uv[:, 0] - 0.5
    fy = uv[:, 1] - 0.5
    c0 = np.floor(fx).astype(np.int64)
    r0 = np.floor(fy).astype(np.int64)
    s, t = fx - c0, fy - r0
    inside = (c0 >= 0) & (r0 >= 0) & (c0 + 1 < camera.width) & (r0 + 1 < camera.height)
    c0 = np.clip(c0, 0, camera.width - 2)
    r0 = np.clip(r0, 0, camera.height - 2)
    cols = np.stack([c0, c0 + 1, c0, c0 + 1], -1)
    rows = np.stack([r0, r0, r0 + 1, r0 + 1], -1)
    w = np.stack([(1 - s) * (1 - t), s * (1 - t), (1 - s) * t, s * t], -1)
    return rows, cols, w, inside


def extract_samples(folder, manifest: Manifest | None = None, texels=None, strict: bool = False,
                    min_image_fraction: float = 0.5, progress: bool = False,
                    camera: int | None = None) -> TexelSamples:
    """BRDF samples of the selected texels from the capture in ``folder`` (docs/method.md §5.1).

    Reads every image once; call it per chunk of texels to bound memory (Q × N × 3
    values). See the module docstring for what is excluded and reported.

    Parameters
    ----------
    folder : path
        The capture folder.
    manifest : Manifest, optional
        Its manifest (default: read from ``folder``).
    texels : None, slice, index array or (rows, cols)
        Which texels (:func:`texel_indices`).
    strict, min_image_fraction
        When missing or corrupt images make the capture unusable (FormatError).
    progress : bool
        Show a progress bar while reading.
    camera : int, optional
        Only this camera's images (Q = its image count, ``wo`` its view directions).
        ``None``: every camera's, joined (:func:`join_samples`; ``wo`` per sample when
        there are several).

    Returns
    -------
    TexelSamples
        ``valid`` is False for every excluded sample, ``exclusions`` says why.
    """
    folder = Path(folder)
    manifest = Manifest.load(folder) if manifest is None else manifest
    if camera is None and manifest.n_cameras > 1:
        return join_samples([extract_samples(folder, manifest, texels, strict, min_image_fraction,
                                             progress, camera=k) for k in range(manifest.n_cameras)])
    manifest = camera_manifest(manifest, camera)
    cam = manifest.camera
    rows, cols = texel_indices(manifest, texels)
    x, wi, dist2, wo = texel_geometry(manifest, rows, cols)
    prow, pcol, pw, inside = bilinear_taps(cam, cam.project(x))
    q, n = wi.shape[:2]
    radiance = np.zeros((q, n, 3))
    blocked = occluded(manifest, x) & inside
    valid = inside & ~blocked
    ex = new_exclusions(manifest, inside, blocked)
    images = manifest.images
    if progress:
        from tqdm import tqdm
        images = tqdm(images, desc="reading images", unit="img", leave=False)
    for k, im in enumerate(images):
        read = image_radiance(folder, im, cam, (prow, pcol, pw, inside), ex)
        if read is None:
            valid[k] = False
        else:
            radiance[k], ok = read
            valid[k] &= ok
    check_usable(folder, manifest, ex, strict, min_image_fraction)
    intensity = np.stack([im.intensity for im in manifest.images])
    rho = brdf_from_radiance(radiance, intensity, wi, dist2)
    valid &= np.all(np.isfinite(rho), axis=-1)
    rho = np.where(valid[..., None], rho, 0.0)
    return TexelSamples(rows, cols, wi, wo, rho, valid, ex)


def new_exclusions(manifest: Manifest, inside, blocked) -> dict:
    """The exclusion report (module docstring) of texels with footprints ``inside`` (N,)
    and LED-bar occlusions ``blocked`` (Q, N) under ``manifest``'s images, before any is read."""
    return {"missing": [], "corrupt": {}, "nonfinite": {}, "saturated": {},
            "outside": int(np.count_nonzero(~inside)),
            "occluded": {im.file: int(c) for im, c in zip(manifest.images, blocked.sum(axis=1)) if c}}


def image_radiance(folder, im, cam: Camera, taps, ex: dict):
    """Radiance (N, 3) at the texels of one image ``im`` of camera ``cam`` (bilinear
    ``taps`` = rows, cols, weights, inside of :func:`bilinear_taps`) and which texels'
    taps are usable (N,), or None where the file is missing or corrupt; what is dropped is
    recorded in ``ex``."""
    prow, pcol, pw, inside = taps
    path = Path(folder) / im.file
    if not path.is_file():
        ex["missing"].append(im.file)
        return None
    try:
        pix = read_channel(path, "RGB", (cam.height, cam.width, 3))
    except FormatError as e:
        ex["corrupt"][im.file] = e.problem
        return None
    values = pix[prow, pcol].astype(np.float64)               # (N, 4, 3) raw pixel values
    finite = np.all(np.isfinite(values), axis=(1, 2))
    saturated = finite & np.any(values >= cam.saturation, axis=(1, 2))
    for key, bad in (("nonfinite", inside & ~finite), ("saturated", inside & saturated)):
        if bad.any():
            ex[key][im.file] = int(bad.sum())
    ok = finite & ~saturated
    radiance = np.where(ok[:, None], np.einsum("nt,ntc->nc", pw, np.nan_to_num(values)), 0.0)
    return radiance / im.exposure_s, ok


def check_usable(folder, manifest, ex, strict, min_image_fraction):
    """Raises FormatError where the missing and corrupt images of ``ex`` make the capture
    unusable (module docstring)."""
    bad = ex["missing"] + list(ex["corrupt"])
    q = len(manifest.images)
    if q == 0:
        raise FormatError(folder / "manifest.json", "lists no images")
    if bad and (strict or (q - len(bad)) < min_image_fraction * q):
        detail = "; ".join([f"{f}: file is missing" for f in ex["missing"]]
                           + [f"{f}: {p}" for f, p in ex["corrupt"].items()])
        why = "strict mode" if strict else (f"only {q - len(bad)} of {q} images usable, "
                                            f"need {min_image_fraction:.0%}")
        raise FormatError(folder, f"unusable capture images ({why}): {detail}")


def summarize_exclusions(ex: dict) -> list[str]:
    """Human-readable lines describing what :func:`extract_samples` dropped."""
    lines = []
    if ex.get("missing"):
        lines.append(f"{len(ex['missing'])} missing image(s) excluded: "
                     + ", ".join(ex["missing"][:5]) + (" ..." if len(ex["missing"]) > 5 else ""))
    for f, p in list(ex.get("corrupt", {}).items())[:5]:
        lines.append(f"corrupt image excluded: {f}: {p}")
    if len(ex.get("corrupt", {})) > 5:
        lines.append(f"... {len(ex['corrupt']) - 5} more corrupt images excluded")
    for key, what in (("nonfinite", "NaN/Inf"), ("saturated", "saturated"),
                      ("occluded", "LED-bar occluded")):
        d = ex.get(key, {})
        if d:
            lines.append(f"{sum(d.values())} {what} texel sample(s) excluded in {len(d)} image(s)")
    if ex.get("outside"):
        lines.append(f"{ex['outside']} texel(s) outside the image (no samples)")
    return lines


def merge_exclusions(a: dict, b: dict) -> dict:
    """Combine the exclusion reports of two chunks of texels."""
    out = {"missing": sorted(set(a.get("missing", [])) | set(b.get("missing", []))),
           "corrupt": {**a.get("corrupt", {}), **b.get("corrupt", {})},
           "outside": a.get("outside", 0) + b.get("outside", 0)}
    for key in ("nonfinite", "saturated", "occluded"):
        d = dict(a.get(key, {}))
        for f, c in b.get(key, {}).items():
            d[f] = d.get(f, 0) + c
        out[key] = d
    return out


def reference_samples(manifest: Manifest, material, texels=None,
                      camera: int | None = None) -> TexelSamples:
    """Exact, noise-free samples of a known material at the texel centres, straight from
    the BRDF (no images): for tests and benchmarks at sizes where images would be huge.
    Every sample is valid (no exclusions, not even LED-bar occlusion); ``camera`` as in
    :func:`extract_samples`."""
    from microfacet.brdf import BRDF
    if camera is None and manifest.n_cameras > 1:
        return join_samples([reference_samples(manifest, material, texels, k)
                             for k in range(manifest.n_cameras)])
    manifest = camera_manifest(manifest, camera)
    rows, cols = texel_indices(manifest, texels)
    _, wi, _, wo = texel_geometry(manifest, rows, cols)
    rho = BRDF(material)(rows[None], cols[None], wi, np.broadcast_to(wo, wi.shape))
    valid = np.ones(wi.shape[:2], bool)
    return TexelSamples(rows, cols, wi, wo, rho, valid, {"missing": [], "corrupt": {},
                        "nonfinite": {}, "saturated": {}, "outside": 0, "occluded": {}})
