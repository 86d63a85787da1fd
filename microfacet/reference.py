"""Closed-form reference rendering of a capture (docs/method.md §4-5), in numpy.

Every image of a capture is rendered exactly as the model says, from its own camera
(``manifest.cameras[image.camera]``, at that camera's size): the ray through each pixel
centre (:class:`~microfacet.capture.Camera`, CV convention) meets the sample plane
z = 0 at X; X falls in the nearest texel of the material (uv convention of
:mod:`microfacet.material`; outside the sample the pixel is 0); the texel's BRDF
(:class:`~microfacet.brdf.BRDF`) gives the radiance of the point light of the image
(:func:`~microfacet.radiometry.radiance_from_brdf`), times the exposure.

Uses: the rig's check of the Mitsuba-simulated camera, and fast ideal captures for the
fitter's tests (:func:`write_reference_capture`, :func:`test_manifest`), so that no rig
is needed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .brdf import BRDF
from .capture import Camera, CaptureImage, Manifest, Sample
from .exr import write_exr
from .material import Material
from .radiometry import light_directions, radiance_from_brdf, view_directions

__all__ = ["pixel_rays", "plane_hits", "radiance_chunks", "image_chunks", "material_brdf_fn", "reference_images",
           "write_reference_capture", "test_manifest"]


def pixel_rays(camera: Camera) -> np.ndarray:
    """World directions (Hpx·Wpx, 3) of the rays through the pixel centres, row-major."""
    cols, rows = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    d_cam = np.stack([(cols - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy,
                      np.ones_like(cols)], axis=-1).reshape(-1, 3)
    d = d_cam @ camera.rotation            # = (Rᵀ d_cam)ᵀ: camera → world
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def plane_hits(manifest: Manifest, camera: int = 0):
    """Where each pixel's ray of camera ``camera`` (an index into ``manifest.cameras``;
    default the primary one) meets the sample: flat pixel indices, world points X (P, 3)
    and texel (rows, cols), for the pixels that see the sample."""
    cam, sample = manifest.cameras[camera], manifest.sample
    c = cam.position
    d = pixel_rays(cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -c[2] / d[:, 2]
    hit = np.isfinite(t) & (t > 0)
    x = c[None, :] + t[:, None] * d
    w, h = sample.texels
    col = np.floor((x[:, 0] / sample.size[0] + 0.5) * w)
    row = np.floor((x[:, 1] / sample.size[1] + 0.5) * h)
    inside = hit & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    pix = np.flatnonzero(inside)
    return pix, x[pix], row[pix].astype(np.int64), col[pix].astype(np.int64)


def material_brdf_fn(material: Material):
    """``brdf_fn(rows, cols, wi, wo)`` of a material: f (Q, N, 3) at texels (N,) for wi
    (Q, N, 3), wo (N, 3) in the texel frame (the form :func:`image_chunks` calls)."""
    brdf = BRDF(material)

    def f(rows, cols, wi, wo):
        return brdf(np.asarray(rows)[None], np.asarray(cols)[None], wi, np.broadcast_to(wo, wi.shape))
    return f


def _camera_groups(manifest: Manifest):
    """(camera index, its images in manifest order) for every camera that took one."""
    for k in range(manifest.n_cameras):
        ims = manifest.images_of(k) if manifest.n_cameras > 1 else manifest.images
        if ims:
            yield k, ims


def _radiance(images, camera: Camera, x, rows, cols, brdf_fn, chunk_evals):
    """:func:`radiance_chunks` of ``images``, all taken by ``camera``."""
    wo = view_directions(camera.position, x)
    step = max(1, chunk_evals // max(len(x), 1))
    for a in range(0, len(images), step):
        ims = images[a:a + step]
        wi, dist2 = light_directions(np.stack([im.light_position for im in ims]), x)
        yield ims, radiance_from_brdf(brdf_fn(rows, cols, wi, wo), np.stack([im.intensity for im in ims]),
                                      wi, dist2)


def radiance_chunks(manifest: Manifest, x, rows, cols, brdf_fn, chunk_evals: int = 1 << 20):
    """Radiance (k, P, 3) reflected towards each image's camera at points ``x`` (P, 3) of
    the sample plane, which lie in texels (``rows``, ``cols``), under the lights of
    ``manifest``, ``k`` images at a time so that about ``chunk_evals`` BRDF values are
    live at once (closed form f L cos θ_i / r², docs/method.md §5.1): yields (images,
    radiance). Every chunk holds the images of one camera (view directions from that
    camera, ``manifest.cameras[image.camera]``); with several cameras the chunks come
    camera by camera, each camera's images in manifest order. ``brdf_fn`` as
    :func:`material_brdf_fn` returns."""
    for k, images in _camera_groups(manifest):
        yield from _radiance(images, manifest.cameras[k], x, rows, cols, brdf_fn, chunk_evals)


def image_chunks(manifest: Manifest, brdf_fn, chunk_pixels: int = 1 << 20):
    """Pixel values (k, Hpx, Wpx, 3) of the images of ``manifest``, ``k`` at a time so that
    about ``chunk_pixels`` BRDF evaluations are live at once: yields (images, values).
    Each image is rendered from its own camera (``manifest.cameras[image.camera]``), at
    that camera's size; every chunk holds one camera's images, and with several cameras
    the chunks come camera by camera (each camera's images in manifest order). Pixel
    value = radiance × exposure_s (capture.py); ``brdf_fn`` as :func:`material_brdf_fn`
    returns."""
    for k, images in _camera_groups(manifest):
        cam = manifest.cameras[k]
        pix, x, rows, cols = plane_hits(manifest, k)
        for ims, rad in _radiance(images, cam, x, rows, cols, brdf_fn, chunk_pixels):
            out = np.zeros((len(ims), cam.height * cam.width, 3), np.float32)
            out[:, pix] = rad * np.array([im.exposure_s for im in ims])[:, None, None]
            yield ims, out.reshape(len(ims), cam.height, cam.width, 3)


def _check_texels(manifest: Manifest, material: Material) -> None:
    if material.width != manifest.sample.texels[0] or material.height != manifest.sample.texels[1]:
        raise ValueError(f"material has {material.width}x{material.height} texels, capture "
                         f"{manifest.sample.texels[0]}x{manifest.sample.texels[1]}")


def reference_images(manifest: Manifest, material: Material, folder=None,
                     chunk_pixels: int = 1 << 20):
    """Pixel values of every image of ``manifest`` for ``material`` (:func:`image_chunks`),
    in manifest order, each image from its own camera: an array (Q, Hpx, Wpx, 3) when
    every image has the same size (always with one camera), else a list of (Hpx, Wpx, 3)
    arrays (cameras of different sizes). With ``folder``, each image is also written
    there as an EXR under its manifest name (atomically)."""
    _check_texels(manifest, material)
    chunks = list(image_chunks(manifest, material_brdf_fn(material), chunk_pixels))
    if manifest.n_cameras == 1:
        out = np.concatenate([v for _, v in chunks])
    else:
        by_image = {id(im): img for ims, v in chunks for im, img in zip(ims, v)}
        out = [by_image[id(im)] for im in manifest.images]
        if len({img.shape for img in out}) <= 1:
            out = np.stack(out) if out else np.zeros((0, 0, 0, 3), np.float32)
    if folder is not None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for im, img in zip(manifest.images, out):
            write_exr(folder / im.file, {"RGB": img})
    return out


def write_reference_capture(folder, manifest: Manifest, material: Material | None = None,
                            noise: float = 0.0, seed: int = 0, brdf_fn=None,
                            provenance: dict | None = None, chunk_pixels: int = 1 << 20) -> Path:
    """Write an ideal capture folder: reference images plus ``manifest.json``, image by
    image (memory: one chunk of :func:`image_chunks`).

    The BRDF is ``material``'s, or ``brdf_fn`` (as :func:`material_brdf_fn` returns) for
    other ground truths; ``provenance`` is then recorded instead of the material's.
    ``noise`` is the relative standard deviation of Gaussian sensor noise, applied per
    pixel and channel as value · (1 + noise · N(0, 1)) (a shot-noise-like model);
    pixels are then clipped at the saturation level of the image's camera, as a sensor
    would. Each image is rendered from its own camera (:func:`image_chunks`).
    """
    if material is not None:
        _check_texels(manifest, material)
        brdf_fn = material_brdf_fn(material)
        provenance = {"source": "microfacet.reference", "material": dict(material.provenance)}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for ims, imgs in image_chunks(manifest, brdf_fn, chunk_pixels):
        for im, img in zip(ims, imgs):
            sat = manifest.cameras[im.camera].saturation
            if noise > 0:
                img = img * (1.0 + noise * rng.standard_normal(img.shape, dtype=np.float32))
            if np.isfinite(sat):
                img = np.minimum(img, sat)
            write_exr(folder / im.file, {"RGB": img})
    manifest.provenance = {**manifest.provenance, **provenance, "noise": noise, "seed": seed}
    manifest.save(folder)
    return folder


def test_manifest(texels=(8, 8), image_size=None, lights=(16, 16), height_m: float = 0.04,
                  sample_size=(0.01, 0.01), camera_distance_m: float = 0.2,
                  camera_theta_deg: float = 45.0, camera_phi_deg: float = -90.0,
                  light_x=(-2.5, 2.5), light_y=(-1.0, 3.5), intensity=0.02,
                  exposure_s: float = 1.0, saturation: float = float("inf"),
                  pixels_per_texel: float = 4.0) -> Manifest:
    """A default capture geometry needing no rig: an oblique camera and a grid of point
    lights ``height_m`` above a small sample.

    The camera sits ``camera_distance_m`` from the sample centre, ``camera_theta_deg``
    from the normal at azimuth ``camera_phi_deg`` (−90° = the −y side), framing the sample
    with about ``pixels_per_texel`` pixels per texel across. The ``lights`` = (nx, ny)
    grid spans ``light_x`` × ``light_y`` in units of ``height_m`` (so the mirror
    direction of the sample centre, at y = +height for a 45° camera, is inside it).
    """
    th, ph = np.radians(camera_theta_deg), np.radians(camera_phi_deg)
    origin = camera_distance_m * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph),
                                           np.cos(th)])
    # Provisional camera with unit focal length, to frame the sample's corners.
    probe = Camera.look_at(origin, [0, 0, 0], [0, 0, 1], 60.0, 2, 2)
    sx, sy = sample_size
    corners = np.array([[a * sx / 2, b * sy / 2, 0.0] for a in (-1, 1) for b in (-1, 1)])
    pc = corners @ probe.rotation.T + probe.translation
    xn, yn = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    if image_size is None:
        w_px = int(np.ceil(pixels_per_texel * texels[0]))
        f = 0.95 * w_px / (xn.max() - xn.min())
        h_px = int(np.ceil((yn.max() - yn.min()) * f / 0.95))
    else:
        w_px, h_px = image_size
        f = 0.95 * min(w_px / (xn.max() - xn.min()), h_px / (yn.max() - yn.min()))
    cx = 0.5 * w_px - f * 0.5 * (xn.max() + xn.min())
    cy = 0.5 * h_px - f * 0.5 * (yn.max() + yn.min())
    cam = Camera(w_px, h_px, f, f, cx, cy, probe.rotation, probe.translation, saturation)
    nx, ny = lights
    xs = np.linspace(light_x[0], light_x[1], nx) * height_m
    ys = np.linspace(light_y[0], light_y[1], ny) * height_m
    rgb = np.broadcast_to(np.asarray(intensity, np.float64), (3,))
    images = [CaptureImage(file=f"img_{j:03d}_{i:03d}.exr", led=i, gantry_mm=1000.0 * ys[j],
                           light_position=[xs[i], ys[j], height_m], intensity=rgb,
                           exposure_s=exposure_s)
              for j in range(ny) for i in range(nx)]
    return Manifest(camera=cam, sample=Sample(tuple(sample_size), tuple(texels)), images=images,
                    rig={"kind": "test_manifest", "lights": [nx, ny], "height_m": height_m},
                    provenance={"source": "microfacet.reference.test_manifest"})


test_manifest.__test__ = False  # not a pytest test, despite the name
