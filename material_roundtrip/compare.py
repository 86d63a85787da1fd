"""Comparisons of the round trip: every method's radiance at the texel centres under the
held-out lights (closed form: f L cos θ_i / r², docs/method.md §5.1), BRDF slices through the
specular peak, and NDF errors against a tabulated ground truth."""
from __future__ import annotations

import numpy as np

from microfacet.capture import Manifest
from microfacet.material import Material
from microfacet.ops import LUMINANCE
from microfacet.reference import material_brdf_fn, radiance_chunks

from .config import FIT, GT, LABELS
from .ground_truth import GroundTruth
from .metrics import ndf_relative_l2, stack_metrics


def texel_radiance(manifest: Manifest, brdf_fn, chunk_evals: int = 1 << 20) -> np.ndarray:
    """Radiance (Q, H, W, 3) float32 of every texel centre under each light of
    ``manifest`` towards that image's own camera (closed form: f L cos θ_i / r²,
    docs/method.md §5.1), in manifest order, evaluated about ``chunk_evals`` BRDF values
    at a time (:func:`microfacet.reference.radiance_chunks`); ``brdf_fn(rows, cols, wi, wo)``."""
    w, h = manifest.sample.texels
    rows, cols = np.divmod(np.arange(w * h), w)
    x = manifest.sample.texel_positions()[rows, cols]
    index = {id(im): q for q, im in enumerate(manifest.images)}
    out = np.empty((len(manifest.images), w * h, 3), np.float32)
    for ims, rad in radiance_chunks(manifest, x, rows, cols, brdf_fn, chunk_evals):
        out[[index[id(im)] for im in ims]] = rad
    return out.reshape(-1, h, w, 3)


def baseline_brdf(model, height: int, width: int):
    """``brdf_fn`` of a baseline fitted to every texel of a ``height`` × ``width`` grid."""
    index = np.full((height, width), -1)
    index[model.rows_, model.cols_] = np.arange(len(model.rows_))

    def f(rows, cols, wi, wo):
        texels = index[rows, cols]
        if np.any(texels < 0):
            raise ValueError("the baseline was not fitted at some of the texels asked for")
        return model.predict(wi, wo, texels)
    return f


def methods_brdf(gt: GroundTruth, fit: Material, baselines: dict) -> dict:
    """``brdf_fn`` of the ground truth, the fit and each baseline, by display name."""
    fns = {GT: gt.brdf, FIT: material_brdf_fn(fit)}
    for name, m in baselines.items():
        fns[LABELS.get(name, name)] = baseline_brdf(m, fit.height, fit.width)
    return fns


def compare_lights(manifest: Manifest, fns: dict) -> tuple[dict, dict]:
    """Texel-space images of every method under the lights of ``manifest`` (each image
    seen from its own camera) and their metrics against the ground truth, over all images."""
    imgs = {n: texel_radiance(manifest, f) for n, f in fns.items()}
    ref = imgs[GT]
    return imgs, {n: stack_metrics(ref, im) for n, im in imgs.items() if n != GT}


def camera_label(manifest: Manifest, camera: int) -> str:
    """A camera's name in tables: its own name, else "camera k"."""
    return manifest.cameras[camera].name or f"camera {camera}"


def per_camera_metrics(manifest: Manifest, imgs: dict) -> dict:
    """{camera label: {method: metrics}} of the images :func:`compare_lights` returned,
    each camera's images on their own (cameras without images are left out)."""
    cams = np.array([im.camera for im in manifest.images], dtype=np.int64)
    ref = imgs[GT]
    out = {}
    for k in range(manifest.n_cameras):
        sel = np.flatnonzero(cams == k)
        if len(sel):
            out[camera_label(manifest, k)] = {n: stack_metrics(ref[sel], im[sel])
                                              for n, im in imgs.items() if n != GT}
    return out


def subsample(manifest: Manifest, count: int, seed: int) -> Manifest:
    """``count`` of the images of ``manifest``, drawn at random (all when fewer); every
    camera is kept."""
    if len(manifest.images) <= count:
        return manifest
    idx = np.sort(np.random.default_rng(seed).choice(len(manifest.images), count, replace=False))
    return Manifest(cameras=list(manifest.cameras), sample=manifest.sample,
                    images=[manifest.images[i] for i in idx])


def chosen_texels(h: int, w: int, k: int) -> list[tuple[int, int]]:
    """``k`` texels spread over the sample: centre, then points along the diagonals."""
    pts = [(h // 2, w // 2), (h // 4, w // 4), (3 * h // 4, w // 4), (h // 4, 3 * w // 4),
           (3 * h // 4, 3 * w // 4)]
    return list(dict.fromkeys(pts))[:k]


def texel_masks(material: Material, name: str) -> np.ndarray | None:
    """A material's bin mask ``name`` (observed / synthesized) per texel, turned into the
    texel frame like its NDF: (H, W, n_theta, n_phi) bool, or None if absent."""
    m = getattr(material, name)
    if m is None:
        return None
    rot = material.grid.rotate(m[material.ndf_index.ravel()].astype(np.float32),
                               material.rotation.ravel())
    return rot.reshape(material.height, material.width, *material.grid.shape) > 0.5


#: Polar angles (degrees) of the BRDF slices of the report and the fixed view elevations
#: of its plane-of-incidence slices.
SLICE_THETA = np.linspace(2.0, 86.0, 43)
SLICE_VIEWS = (20.0, 45.0, 70.0)


def _direction(theta_deg, phi):
    t = np.radians(theta_deg)
    return np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], -1)


def brdf_slices(fns: dict, texel, view_azimuth: float) -> dict:
    """Luminance of each method's BRDF (``fns``: name → brdf_fn) at one ``texel`` (row,
    col) along the curves the report plots, in the plane of the rig's camera azimuth
    ``view_azimuth`` (texel frame, radians): the mirror configuration θ_i = θ_o = θ over
    θ, where the specular peak sits (the rig sees it only near its camera's elevation),
    and the plane of incidence at each θ_o of SLICE_VIEWS over a signed θ_i (negative:
    on the mirror side)."""
    def luminance(fn, wi, wo):
        n = len(wo)
        rows, cols = np.full(n, texel[0]), np.full(n, texel[1])
        return (fn(rows, cols, wi[None], wo)[0] @ LUMINANCE).tolist()

    wo = _direction(SLICE_THETA, view_azimuth)
    mirror = wo * np.array([-1.0, -1.0, 1.0])
    out = {"texel": [int(t) for t in texel], "view_azimuth_deg": float(np.degrees(view_azimuth)),
           "theta_deg": SLICE_THETA.tolist(),
           "mirror": {n: luminance(f, mirror, wo) for n, f in fns.items()}, "plane_of_incidence": {}}
    signed = np.concatenate([-SLICE_THETA[::-1], SLICE_THETA])
    wi = _direction(np.abs(signed), view_azimuth + np.where(signed < 0, np.pi, 0.0))
    for t in SLICE_VIEWS:
        wo = np.broadcast_to(_direction(t, view_azimuth), wi.shape)
        out["plane_of_incidence"][f"{t:g}"] = {"theta_i_deg": signed.tolist(),
                                               **{n: luminance(f, wi, wo) for n, f in fns.items()}}
    return out


def ndf_errors(gt: Material, fit: Material, partial: Material) -> dict:
    """Relative L2 errors of the fitted NDFs against the ground truth, averaged over
    texels: over all bins, over the bins the partial fit observed and over the others
    (filled by synthesis; for the partial material, by its fallback)."""
    g = gt.grid
    ref, est = gt.texel_ndfs(), fit.texel_ndfs()
    out = {"all_bins": float(np.mean(ndf_relative_l2(g, est, ref)))}
    obs = texel_masks(partial, "observed")
    un = ~obs
    some = un.any(axis=(-2, -1))
    out["observed_bins"] = float(np.mean(ndf_relative_l2(g, est, ref, obs)))
    if some.any():
        out["unobserved_bins"] = float(np.mean(ndf_relative_l2(g, est, ref, un)[some]))
        out["unobserved_bins_before_synthesis"] = float(np.mean(
            ndf_relative_l2(g, partial.texel_ndfs(), ref, un)[some]))
    out["ks_rel_error"] = float(np.mean(np.abs(fit.ks - gt.ks)) / max(float(np.mean(gt.ks)), 1e-12))
    out["albedo_abs_error"] = float(np.mean(np.abs(fit.albedo - gt.albedo)))
    out["eta_abs_error"] = float(np.mean(np.abs(fit.eta - gt.eta)))
    return out


def ndf_rows(gt: GroundTruth, fit: Material, partial: Material, ggx: Material | None, texels) -> list:
    """The rows of the NDF figure: per texel, each method's NDF and its hatched bins."""
    obs = texel_masks(partial, "observed")
    syn = texel_masks(fit, "synthesized")
    rows = []
    for r, c in texels:
        panels = {}
        if gt.material is not None:
            panels["ground truth"] = (gt.material.texel_ndfs(r, c), None)
        panels["partial (hatched: unobserved)"] = (partial.texel_ndfs(r, c), ~obs[r, c])
        panels["synthesised (hatched: filled)"] = (fit.texel_ndfs(r, c),
                                                   None if syn is None else syn[r, c])
        if ggx is not None:
            panels["GGX baseline"] = (ggx.texel_ndfs(r, c), None)
        rows.append((f"texel ({r}, {c})", panels))
    return rows
