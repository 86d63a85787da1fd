"""The round trip: from a known ground truth through a simulated capture, the fit
(docs/method.md §5-6) and the analytic baselines (§7) back to images, compared.

    summary = run_roundtrip("scenes/default_gt.json", "out/demo")

One function per stage, each writing into the output folder so it can be inspected
(and re-rendered):

1. :func:`load_stage`: the ground truth (:mod:`.ground_truth`) and the rig's lights,
   split into the fit's lights and held-out ones (every k-th light position, for every
   camera; never seen by any fit);
2. :func:`capture_stage`: ``capture/``, simulated in closed form or with Mitsuba (:mod:`.capture`);
3. :func:`fit_stage`: ``fit/`` (the tabulated material) and ``partial/`` (before synthesis);
4. :func:`baselines_stage`: ``baselines/``, isotropic Ward, anisotropic Ward and anisotropic
   GGX fitted per texel to the same samples (:mod:`fitter.baselines`, :mod:`fitter.ggx_baseline`);
5. :func:`held_out_stage`: every method under the held-out lights, in texel space;
6. :func:`novel_views_stage`: Mitsuba renders of a sphere and a draped cloth under an
   environment map and a point light (:mod:`.novel_views`);
7. :func:`figures_stage` and :func:`.report.write_report`: BRDF slices, NDFs, maps, and
   ``index.html`` with ``report.json``.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fitter.baseline_capture import fit_baselines_to_capture, ward_maps
from fitter.ggx_baseline import AnisotropicGGX
from microfacet.capture import Manifest
from microfacet.exr import write_exr
from microfacet.material import Material

from . import captions
from . import figures as fig
from .capture import capture_manifest, simulate_capture, split_lights
from .compare import (brdf_slices, camera_label, chosen_texels, compare_lights, methods_brdf, ndf_errors,
                      ndf_rows, per_camera_metrics, subsample)
from .config import FIT, GT, LABELS, RoundTripConfig
from .export_stage import export_stage
from .ground_truth import GroundTruth, load_ground_truth, reciprocity
from .metrics import image_metrics
from .report import psnr_table, write_report


class _Stages:
    """Timings of the stages, and a progress line per stage."""

    def __init__(self, progress: bool):
        self.progress = progress
        self.times = {}

    @contextmanager
    def __call__(self, name):
        if self.progress:
            print(f"[roundtrip] {name} ...", flush=True)
        t = time.perf_counter()
        yield
        self.times[name] = time.perf_counter() - t
        if self.progress:
            print(f"[roundtrip] {name}: {self.times[name]:.1f} s", flush=True)


@dataclass
class _Lights:
    """The capture geometry of a round trip: all lights, and the fit's and held-out ones."""

    all: Manifest
    fit: Manifest
    held_out: Manifest


@dataclass
class _Baselines:
    """The fitted baselines, what renders each (by display name), and the GGX one as a material."""

    models: dict
    bsdfs: dict
    materials: dict


def load_stage(gt_spec, out: Path, config: RoundTripConfig) -> tuple[GroundTruth, _Lights]:
    """The ground truth and the capture geometry, split into fit and held-out lights."""
    gt = load_ground_truth(gt_spec, out / "ground_truth", config.texels)
    texels = (gt.material.width, gt.material.height) if gt.material is not None else config.texels
    manifest = capture_manifest(config, texels)
    return gt, _Lights(manifest, *split_lights(manifest, config.heldout_every))


def capture_stage(out: Path, gt: GroundTruth, lights: _Lights, config: RoundTripConfig) -> Path:
    """The fit's images in ``out/capture``; the held-out lights' manifest in ``out/heldout``
    (no images: they are compared in closed form)."""
    capture = simulate_capture(out / "capture", lights.fit, gt, config)
    (out / "heldout").mkdir(exist_ok=True)
    lights.held_out.save(out / "heldout")
    return capture


def fit_stage(capture: Path, out: Path, config: RoundTripConfig) -> tuple[Material, Material, dict]:
    """``fit-material fit`` on the capture (:func:`fitter.pipeline.fit_capture`: partial fit,
    synthesis, refit): the completed material (``out/fit``), the partial one
    (``out/partial``) and the fit's statistics. Chunks of 2048 texels."""
    from fitter.pipeline import fit_capture

    r = fit_capture(capture, out / "fit", chunk=2048, lobes=config.lobes, eta_pooling=config.eta_pooling,
                    lobe_fallback=config.lobe_fallback, dictionary=config.dictionary,
                    progress=config.progress)
    r.partial.save(out / "partial")
    return r.material, r.partial, r.stats


def baselines_stage(capture: Path, out: Path, config: RoundTripConfig, h: int, w: int) -> _Baselines:
    """The baselines fitted to the capture, saved in ``out/baselines``: the GGX one as a
    material folder (rendered by ``tabulated_microfacet``), the Ward ones as Ward
    parameter folders (rendered by ``ward``)."""
    models = fit_baselines_to_capture(capture, config.baselines, progress=config.progress)
    bsdfs, materials = {}, {}
    for name, m in models.items():
        folder = out / "baselines" / name
        if isinstance(m, AnisotropicGGX):
            materials[name] = m.to_material(h, w)
            materials[name].save(folder)
            bsdfs[LABELS[name]] = {"type": "tabulated_microfacet", "filename": str(folder.resolve())}
        else:
            ward_maps(m, h, w).save(folder)
            bsdfs[LABELS[name]] = {"type": "ward", "filename": str(folder.resolve())}
    return _Baselines(models, bsdfs, materials)


def baseline_summary(models: dict) -> dict:
    """Per baseline: the mean residual and the median of each scalar parameter."""
    return {n: {"rss_mean": float(np.mean(m.rss_)),
                **{k: float(np.median(v)) for k, v in m.params_.items() if v.ndim == 1}}
            for n, m in models.items()}


def held_out_stage(lights: _Lights, fns: dict, fig_dir: Path, config: RoundTripConfig):
    """Every method under the held-out lights, each image seen from its own camera (and,
    for reference, as many of the fit's lights), and pictures of three held-out lights.
    Returns (held-out metrics over all held-out images, fit-light metrics, figures,
    held-out metrics per camera: {camera label: metrics}, None with one camera)."""
    held_imgs, held_metrics = compare_lights(lights.held_out, fns)
    per_camera = per_camera_metrics(lights.held_out, held_imgs) if lights.held_out.n_cameras > 1 else None
    _, train_metrics = compare_lights(subsample(lights.fit, len(lights.held_out.images), config.seed), fns)
    ref = held_imgs[GT]
    figures = []
    for k in _showcase_lights(ref, 3):
        im = lights.held_out.images[k]
        view = f", seen from {camera_label(lights.held_out, im.camera)}" if per_camera else ""
        per = {n: image_metrics(ref[k], v[k]) for n, v in held_imgs.items() if n != GT}
        p = fig.comparison_figure(fig_dir / f"heldout_light_{k:03d}.png",
                                  {n: v[k] for n, v in held_imgs.items()}, GT,
                                  f"held-out light {im.file} at {np.round(im.light_position * 1e3, 1).tolist()} mm "
                                  f"(texel space{view})", per)
        figures.append((p, captions.HELD_OUT_LIGHT.format(file=im.file)))
    return held_metrics, train_metrics, figures, per_camera


def novel_views_stage(out: Path, bsdfs: dict, fig_dir: Path, config: RoundTripConfig):
    """Every method rendered in every novel view (scenes kept in ``out/scenes``, images in
    ``out/renders``), compared on the object's pixels with the ground truth, and each
    view's noise floor. Returns (metrics, noise floors, figures)."""
    from .novel_views import VIEWS, object_mask, scene_xml, write_scene_assets

    views = config.views or VIEWS
    assets = write_scene_assets(out / "scenes")
    for shape, light in views:
        for n, b in bsdfs.items():
            if isinstance(b, dict):
                scene_xml(out / "scenes" / f"{shape}_{light}_{_slug(n)}.xml", assets[shape], light, b,
                          assets["envmap"], config.resolution,
                          config.reference_spp if n == GT else config.spp)
    renders, floor = _render(bsdfs, assets, views, config)
    masks = {s: object_mask(assets[s], config.resolution) for s in {v[0] for v in views}}
    metrics, floors, figures = {}, {}, []
    rdir = out / "renders"
    rdir.mkdir(exist_ok=True)
    for (shape, light), imgs in renders.items():
        key = f"{shape} / {light}"
        ref = imgs[GT]
        metrics[key] = {n: image_metrics(ref, v, masks[shape]) for n, v in imgs.items() if n != GT}
        floors[key] = image_metrics(ref, floor[(shape, light)], masks[shape])
        for n, v in imgs.items():
            write_exr(rdir / f"{shape}_{light}_{_slug(n)}.exr", {"RGB": v})
        lighting = captions.LIGHTING[light]
        p = fig.comparison_figure(fig_dir / f"view_{shape}_{light}.png", imgs, GT,
                                  f"novel view: {shape} under {lighting}", metrics[key])
        figures.append((p, captions.NOVEL_VIEW.format(shape=shape, lighting=captions.LIGHTING_CAPTION[light],
                                                              config=config)))
    return metrics, floors, figures


def figures_stage(gt: GroundTruth, fit: Material, partial: Material, baselines: _Baselines,
                  fns: dict, manifest: Manifest, fig_dir: Path, config: RoundTripConfig) -> tuple[dict, dict]:
    """BRDF slices of the centre texel (in the plane of the primary camera's azimuth),
    NDFs of chosen texels and the parameter maps. Returns (the slices' values, figures)."""
    h, w = fit.height, fit.width
    centre = (h // 2, w // 2)
    cam = manifest.camera.position - manifest.sample.texel_positions()[centre]
    slices = brdf_slices(fns, centre, float(np.arctan2(cam[1], cam[0])))
    view_theta = 90.0 - float(np.degrees(np.arctan2(cam[2], np.hypot(cam[0], cam[1]))))
    figures = {"slices": [(fig.brdf_slices_figure(fig_dir / "brdf_slices.png", slices, view_theta,
                                                  f"BRDF slices at texel {list(centre)} (luminance)"),
                           captions.BRDF_SLICES.format(view_theta=view_theta))]}
    ggx = baselines.materials.get("ggx_aniso")
    rows = ndf_rows(gt, fit, partial, ggx, chosen_texels(h, w, config.ndf_texels))
    figures["ndf"] = [(fig.ndf_figure(fig_dir / "ndf_texels.png", fit.grid, rows,
                                      "NDFs of chosen texels (projected hemisphere, log scale)"),
                       captions.NDFS)]
    mats = {"ground truth": gt.material, "fit": fit, "GGX baseline": ggx}
    figures["maps"] = [(fig.maps_figure(fig_dir / "maps.png", {k: v for k, v in mats.items() if v is not None},
                                        "per-texel parameters"), captions.MAPS)]
    return slices, figures


def material_summary(gt: GroundTruth, fit: Material, partial: Material) -> dict:
    """The ground truth's reciprocity (:func:`.ground_truth.reciprocity`), NDF errors
    (tabulated ground truths), coverage, the fitted η's spread, the dictionary's size and
    error, and what the fit could not determine (its flags)."""
    out = {"ground_truth_reciprocity": reciprocity(gt)}
    if gt.material is not None:
        out["ndf_errors"] = ndf_errors(gt.material, fit, partial)
    out["coverage_mean"] = float(np.mean(fit.coverage))
    # η near 1 makes F̂ = F/F(1; η) explode at grazing angles (novel views)
    out["fit_eta"] = {"percentiles_5_50_95": np.percentile(fit.eta, [5, 50, 95]).tolist(),
                      "fraction_below_1.1": float(np.mean(fit.eta < 1.1))}
    out["partial_coverage_mean"] = float(np.mean(partial.coverage))
    if "dictionary" in fit.provenance:
        out["fit_dictionary"] = fit.provenance["dictionary"]
    out["fit_flags"] = fit.provenance.get("fit_flags", {})
    out["fit_undetermined"] = fit.provenance.get("undetermined", [])
    if fit.fit_residual is not None:
        out["fit_residual_percentiles_50_95"] = np.percentile(fit.fit_residual, [50, 95]).tolist()
    return out


def run_roundtrip(gt_spec, out_dir, config: RoundTripConfig | None = None) -> dict:
    """The whole round trip on the ground truth ``gt_spec`` into ``out_dir``.

    Parameters
    ----------
    gt_spec : path
        A material folder, a recipe ``.json``, a Mitsuba ``.bsdf`` or ``.xml`` BSDF.
    out_dir : path
        The output folder (capture, fits, baselines, renders, report).
    config : RoundTripConfig, optional
        What to do; the defaults are the ``roundtrip`` command's.

    Returns
    -------
    dict
        The summary that is also written to ``report.json``.
    """
    config = config or RoundTripConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    stage = _Stages(config.progress)
    summary: dict = {"ground_truth": str(gt_spec), "config": config.to_json()}

    with stage("ground truth"):
        gt, lights = load_stage(gt_spec, out, config)
    w, h = lights.all.sample.texels
    summary.update(ground_truth_name=gt.name, texels=[w, h],
                   lights={"fit": len(lights.fit.images), "held_out": len(lights.held_out.images)})
    if lights.all.n_cameras > 1:
        summary["cameras"] = [camera_label(lights.all, k) for k in range(lights.all.n_cameras)]
    with stage("capture"):
        capture = capture_stage(out, gt, lights, config)
    with stage("fit"):
        fit, partial, summary["fit"] = fit_stage(capture, out, config)
    with stage("baselines"):
        baselines = baselines_stage(capture, out, config, h, w)
    summary["baselines"] = baseline_summary(baselines.models)

    fns = methods_brdf(gt, fit, baselines.models)
    figures = {}
    with stage("held-out lights"):
        summary["held_out_lights"], summary["fit_lights"], figures["lights"], per_camera = \
            held_out_stage(lights, fns, fig_dir, config)
        if per_camera is not None:
            summary["held_out_lights_per_camera"] = per_camera
    figures["views"] = []
    if config.render:
        bsdfs = {GT: gt.bsdf_dict(), FIT: {"type": "tabulated_microfacet", "filename": str((out / "fit").resolve())},
                 **baselines.bsdfs}
        with stage("novel views"):
            summary["views"], summary["views_noise_floor"], figures["views"] = \
                novel_views_stage(out, bsdfs, fig_dir, config)
    if config.export:
        with stage("export"):
            summary["export"] = export_stage(out, gt, fit, lights.held_out, config)
    with stage("figures"):
        summary["brdf_slices"], more = figures_stage(gt, fit, partial, baselines, fns, lights.all, fig_dir, config)
        figures.update(more)
        summary.update(material_summary(gt, fit, partial))
        table = {"held-out lights": {n: v["psnr"] for n, v in summary["held_out_lights"].items()}}
        table.update({key: {n: v["psnr"] for n, v in mm.items()} for key, mm in summary.get("views", {}).items()})
        figures["psnr"] = [(fig.psnr_bar_figure(fig_dir / "psnr.png", table,
                                                f"PSNR against the ground truth: {gt.name}"), captions.PSNR)]

    summary["timings_s"] = stage.times
    summary["psnr_table"] = psnr_table(summary)
    write_report(out, summary, figures)
    return summary


def _render(bsdfs, assets, views, config):
    """Every view of every BSDF at ``config.spp``; the ground truth (``bsdfs[GT]``) at
    ``config.reference_spp`` with its own seed, so that its noise is small and correlated
    with no method's. Returns the renders and, per view, the ground truth at the methods'
    spp and seed: its PSNR against the reference is the noise floor of the comparison."""
    from .novel_views import render_views

    methods = {n: b for n, b in bsdfs.items() if n != GT}
    bar = None
    if config.progress:
        from tqdm import tqdm
        work = len(views) * (len(methods) + 1 + config.reference_spp / config.spp)
        bar = tqdm(total=round(work), desc="rendering", unit="img", leave=False)
    try:
        args = (assets, views, config.resolution)
        reference = render_views({GT: bsdfs[GT]}, *args, config.reference_spp, config.seed + 1)
        if bar is not None:
            bar.update(round(len(views) * config.reference_spp / config.spp))
        at_spp = render_views({GT: bsdfs[GT], **methods}, *args, config.spp, config.seed, bar)
    finally:
        if bar is not None:
            bar.close()
    floor = {v: at_spp[v].pop(GT) for v in views}
    return {v: {GT: reference[v][GT], **at_spp[v]} for v in views}, floor


def _showcase_lights(ref, k):
    """Held-out lights to show: the brightest, and ones at quantiles of brightness."""
    e = ref.reshape(len(ref), -1).mean(1)
    order = np.argsort(e)[::-1]
    picks = [order[0]] + [order[int(q * (len(order) - 1))] for q in (0.1, 0.3)]
    return list(dict.fromkeys(int(p) for p in picks))[:k]


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name.lower()).strip("_")
