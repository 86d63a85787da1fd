"""The round trip (issue 6): from a known ground truth through a simulated capture, the
fit (method.md §5-6) and the analytic baselines (§7) back to images, compared.

    summary = run_roundtrip("scenes/default_gt.json", "out/demo")

Stages, each written into the output folder so it can be inspected (and re-rendered):

1. ground truth: a material folder, a recipe for :func:`microfacet.procedural.
   tabulate_material` (JSON, like ``scenes/default_gt.json``), a Mitsuba BSDF file such
   as an RGL ``.bsdf`` (rendered with ``measured``) or a Mitsuba XML file holding a BSDF;
2. capture/: the rig's light positions (``scenes/rig.json`` unless told otherwise),
   split into the lights used by the fit and held-out lights (every k-th image, never
   seen by any fit); the fit images are simulated — in closed form (numpy, exact,
   :mod:`microfacet.reference`) or with Mitsuba through the rig's simulated camera;
3. fit/ (the tabulated material) and partial/ (before synthesis), by the fitter;
4. baselines/: isotropic Ward, anisotropic Ward, anisotropic GGX fitted per texel to the
   same samples (:mod:`fitter.baselines`);
5. comparisons: held-out lights in texel space (closed form: radiance = f L cos θ_i / r²
   at every texel centre) and novel views rendered in Mitsuba (a sphere and a draped
   cloth, under an environment map and under a point light);
6. the report: index.html, report.json and the PNGs (:mod:`fitter.report`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from microfacet.capture import CaptureImage, Manifest
from microfacet.exr import FormatError, write_exr
from microfacet.material import Material
from microfacet.reference import material_brdf_fn, radiance_chunks

from . import report as rep
from .baselines import BASELINES, AnisotropicGGX, WardMaps, fit_baselines_to_capture

SCENES = Path(__file__).resolve().parents[1] / "scenes"
DEFAULT_GT = SCENES / "default_gt.json"
RGL_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "rgl"

FIT = "tabulated"                  # our fitted model's name in tables and figures
GT = "ground truth"
LABELS = {"ward_iso": "Ward iso", "ward_aniso": "Ward aniso", "ggx_aniso": "GGX aniso"}


# -- configuration ----------------------------------------------------------------------------
@dataclass
class RoundTripConfig:
    """What the round trip does; the defaults are the ``roundtrip`` command's."""

    geometry: str = "rig"                  # "rig" (the rig file) or "reference" (see capture_manifest)
    rig: str | None = None                 # rig file (default scenes/rig.json)
    rig_overrides: dict = field(default_factory=dict)   # e.g. {"gantry": {"step_mm": 10}}
    texels: tuple[int, int] | None = None  # texel grid for BSDF ground truths
    heldout_every: int = 5                 # every k-th image is held out
    capture: str = "mitsuba"               # the rig's simulated camera, or "closed-form" (numpy)
    noise: float = 0.0                     # relative sensor noise of the capture
    lobes: int | str = "auto"              # GGX lobes of the fitter's shape prior (fit --lobes)
    pool_eta: bool = False                 # one η for the sample (fit --pool-eta)
    dictionary: int | None = None          # fit --dictionary K: K canonical NDFs, index and rotation
    baselines: tuple[str, ...] = tuple(BASELINES)
    views: tuple = None                    # default: novel_views.VIEWS
    resolution: int = 128
    spp: int = 256                         # samples per pixel of each method's views
    reference_spp: int = 1024              # of the ground truth's views (own seed)
    render: bool = True
    ndf_texels: int = 3
    progress: bool = True
    seed: int = 0

    def to_json(self) -> dict:
        return asdict(self)


# -- ground truth ---------------------------------------------------------------------------------
@dataclass
class GroundTruth:
    """A known material: ``material`` when tabulated, else a Mitsuba BSDF (``mitsuba``)
    that is spatially uniform across the sample."""

    name: str
    source: str
    material: Material | None = None
    folder: Path | None = None        # material folder (tabulated ground truth)
    mitsuba: dict | None = None       # Mitsuba BSDF dictionary (other ground truths)
    _brdf: object = field(default=None, repr=False, compare=False)     # brdf_fn of ``material``
    _loaded: object = field(default=None, repr=False, compare=False)    # mi.BSDF of ``mitsuba``

    def bsdf_dict(self):
        """What Mitsuba renders: a BSDF dictionary, or a loaded BSDF (from an XML file)."""
        if self.material is not None:
            return {"type": "tabulated_microfacet", "filename": str(self.folder)}
        return dict(self.mitsuba) if isinstance(self.mitsuba, dict) else self.mitsuba

    def brdf(self, rows, cols, wi, wo) -> np.ndarray:
        """f (Q, N, 3) at texels (N,) for wi (Q, N, 3), wo (N, 3), texel frame."""
        if self.material is not None:
            if self._brdf is None:
                self._brdf = material_brdf_fn(self.material)     # σ tables once, not per call
            return self._brdf(rows, cols, wi, wo)
        if self._loaded is None:
            self._loaded = load_mitsuba_bsdf(self.mitsuba)     # e.g. an RGL file, once
        return mitsuba_brdf(self._loaded, wi, wo)


def load_mitsuba_bsdf(bsdf):
    """A Mitsuba BSDF dictionary loaded (in the plugin's JIT variant); a loaded BSDF as it is."""
    import mitsuba as mi

    import mitsuba_plugin  # noqa: F401  (the JIT variant)

    return mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf


def mitsuba_brdf(bsdf, wi, wo, chunk: int = 1 << 21) -> np.ndarray:
    """f(i, o) of a spatially uniform Mitsuba BSDF (RGB), evaluated by Mitsuba.

    Mitsuba's ``eval`` takes the camera direction as ``si.wi`` and the light direction
    as its argument, and returns f · cos θ_light; the frame is the texel frame.
    """
    import drjit as dr
    import mitsuba as mi

    obj = load_mitsuba_bsdf(bsdf)
    shape = wi.shape[:-1]
    a, b = wi.reshape(-1, 3), np.broadcast_to(wo, wi.shape).reshape(-1, 3)
    out = np.zeros((len(a), 3))
    ctx = mi.BSDFContext()
    frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    for s in range(0, len(a), chunk):
        n = len(a[s:s + chunk])
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.sh_frame = frame
        si.n = mi.Normal3f(0, 0, 1)
        si.uv = mi.Point2f(0.5, 0.5)
        si.wi = mi.Vector3f(np.ascontiguousarray(b[s:s + chunk].T, np.float32))
        v = obj.eval(ctx, si, mi.Vector3f(np.ascontiguousarray(a[s:s + chunk].T, np.float32)))
        out[s:s + n] = np.array(v, dtype=np.float64).T[:, :3]
    cos_l = a[:, 2]
    f = np.where(cos_l[:, None] > 0, out / np.maximum(cos_l, 1e-9)[:, None], 0.0)
    return f.reshape(*shape, 3)


def _is_material_folder(p: Path) -> bool:
    return p.is_dir() and (p / "material.json").is_file()


def load_ground_truth(spec, folder, texels=None) -> GroundTruth:
    """Resolve ``spec`` (see the module docstring); a recipe is tabulated and saved as a
    material folder in ``folder`` (the renderer needs one)."""
    from microfacet.procedural import tabulate_material

    p = Path(spec)
    folder = Path(folder)
    if _is_material_folder(p):
        return GroundTruth(p.name, str(p), Material.load(p), p.resolve())
    if not p.exists():
        raise FormatError(p, "ground truth not found (expected a material folder, a recipe "
                             ".json, a Mitsuba .bsdf file or a Mitsuba .xml BSDF)")
    if p.suffix == ".json":
        try:
            recipe = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise FormatError(p, f"not valid JSON ({e})") from e
        args = {k: v for k, v in recipe.items() if not k.startswith("_") and k not in ("name", "description")}
        if texels is not None:
            args["texels"] = texels
        if "texels" in args:
            args["texels"] = tuple(args["texels"])
        try:
            mat = tabulate_material(**args)
        except (TypeError, ValueError) as e:
            raise FormatError(p, f"bad material recipe ({e})") from e
        mat.provenance = {**mat.provenance, "recipe": str(p), "description": recipe.get("description", "")}
        mat.save(folder / "material")
        return GroundTruth(recipe.get("name", p.stem), str(p), mat, (folder / "material").resolve())
    if p.suffix == ".bsdf":
        return GroundTruth(p.stem, str(p), mitsuba={"type": "measured", "filename": str(p.resolve())})
    if p.suffix == ".xml":
        import mitsuba as mi

        import mitsuba_plugin  # noqa: F401
        try:
            obj = mi.load_file(str(p))
        except Exception as e:  # Mitsuba raises RuntimeError with its parser's message
            raise FormatError(p, f"Mitsuba could not load it ({e})") from e
        if not isinstance(obj, mi.BSDF):
            raise FormatError(p, "the file must hold a single <bsdf> element")
        return GroundTruth(p.stem, str(p), mitsuba=obj)
    raise FormatError(p, "unknown ground-truth kind (expected a material folder, .json, .bsdf or .xml)")


# -- capture geometry -----------------------------------------------------------------------------
def rig_manifest(config: RoundTripConfig, texels=None) -> Manifest:
    """Every light position of the rig's plan (no images yet), from the rig file."""
    from rig.config import RigConfig
    from rig.plan import make_plan

    rig = RigConfig.load(config.rig)
    over = {k: dict(v) for k, v in config.rig_overrides.items()}
    if texels is not None:
        over.setdefault("sample", {})["texels"] = list(texels)
    if over:
        rig = rig.with_overrides(**over)
    images = [CaptureImage(file=e.file, led=e.led, gantry_mm=e.gantry_mm,
                           light_position=rig.light_position(e.gantry_mm, e.led),
                           intensity=rig.nominal_intensity(), exposure_s=e.exposure_s)
              for e in make_plan(rig)]
    return Manifest(camera=rig.camera(), sample=rig.sample(), images=images, rig=rig.to_json(),
                    provenance={"source": "fitter.roundtrip.rig_manifest"})


def capture_manifest(config: RoundTripConfig, texels=None) -> Manifest:
    """The capture geometry: the rig's (``geometry="rig"``, :func:`rig_manifest`) or the
    fitter's reference geometry (``"reference"``: :func:`microfacet.reference.test_manifest`,
    a 1 cm sample under a 20 × 20 grid of lights 4 cm above it, camera at 45°)."""
    if config.geometry == "rig":
        return rig_manifest(config, texels)
    if config.geometry == "reference":
        from microfacet.reference import test_manifest
        return test_manifest(texels=tuple(texels or (8, 8)), lights=(20, 20))
    raise ValueError(f"unknown capture geometry {config.geometry!r} (rig or reference)")


def split_lights(manifest: Manifest, every: int) -> tuple[Manifest, Manifest]:
    """(fit, held-out): every ``every``-th image (offset to the middle) is held out."""
    if every < 2:
        raise ValueError(f"heldout_every must be at least 2, got {every}")
    off = every // 2
    held = [im for k, im in enumerate(manifest.images) if k % every == off]
    fit = [im for k, im in enumerate(manifest.images) if k % every != off]

    def sub(ims):
        return Manifest(manifest.camera, manifest.sample, list(ims), dict(manifest.calibration),
                        dict(manifest.rig), dict(manifest.provenance))
    return sub(fit), sub(held)


def closed_form_capture(folder, manifest: Manifest, gt: GroundTruth, noise: float = 0.0,
                        seed: int = 0, chunk_pixels: int = 1 << 21) -> Path:
    """Write an ideal capture of ``gt`` (no rendering: the exact model of method.md §5.1,
    :func:`microfacet.reference.write_reference_capture`); Mitsuba BSDFs are evaluated
    with Mitsuba at the same pixel-centre rays."""
    from microfacet.reference import write_reference_capture

    if gt.material is not None:
        return write_reference_capture(folder, manifest, gt.material, noise=noise, seed=seed)
    return write_reference_capture(folder, manifest, noise=noise, seed=seed, brdf_fn=gt.brdf,
                                   provenance={"source": "fitter.roundtrip.closed_form_capture",
                                               "ground_truth": gt.source},
                                   chunk_pixels=chunk_pixels)


def mitsuba_capture(folder, manifest: Manifest, gt: GroundTruth, config: RoundTripConfig) -> Path:
    """Simulate the capture with Mitsuba through the rig's simulated camera."""
    import mitsuba_plugin  # noqa: F401  (the variant and tabulated_microfacet)
    try:
        from rig.simulate import simulate_capture
    except ImportError as e:
        raise RuntimeError("the rig's Mitsuba capture (rig.simulate) is not available; "
                           "use --capture closed-form") from e
    return simulate_capture(folder, manifest, gt.bsdf_dict(), progress=config.progress)


def capture_key(gt: GroundTruth, manifest: Manifest, config: RoundTripConfig) -> str:
    """Fingerprint of what a capture depends on: the ground truth, the lights, the
    camera and the simulation settings."""
    import hashlib

    h = hashlib.sha256()
    if gt.material is not None:
        for a in (gt.material.ndf, gt.material.ndf_index, gt.material.rotation, gt.material.ks,
                  gt.material.eta, gt.material.albedo):
            h.update(np.ascontiguousarray(a).tobytes())
    else:
        h.update(repr(gt.mitsuba if isinstance(gt.mitsuba, dict) else gt.source).encode())
    h.update(json.dumps([manifest.camera.to_json(), [im.to_json() for im in manifest.images],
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


# -- the fit ----------------------------------------------------------------------------------------
def fit_capture(capture, out, progress: bool = True, lobes: int | str = "auto",
                pool_eta: bool = False, dictionary: int | None = None) -> tuple[Material, Material, dict]:
    """``fit-material fit`` on the capture (:func:`fitter.fit_cli.fit_capture`: partial fit,
    synthesis, refit; method.md §5-6): the completed material (saved to ``out``), the
    partial one and the fit's statistics. Chunks of 2048 texels, PartialNDFFit's own."""
    from .fit_cli import fit_capture as fit

    r = fit(capture, out, chunk=2048, lobes=lobes, pool_eta=pool_eta, dictionary=dictionary,
            progress=progress)
    return r.material, r.partial, r.stats


# -- comparisons -------------------------------------------------------------------------------------
def texel_radiance(manifest: Manifest, brdf_fn, chunk_evals: int = 1 << 20) -> np.ndarray:
    """Radiance (Q, H, W, 3) float32 of every texel centre under each light of
    ``manifest`` (closed form: f L cos θ_i / r², method.md §5.1), evaluated about
    ``chunk_evals`` BRDF values at a time; ``brdf_fn(rows, cols, wi, wo)``."""
    w, h = manifest.sample.texels
    rows, cols = np.divmod(np.arange(w * h), w)
    x = manifest.sample.texel_positions()[rows, cols]
    out = np.concatenate([rad.astype(np.float32) for _, rad in
                          radiance_chunks(manifest, x, rows, cols, brdf_fn, chunk_evals)])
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


def _methods_brdf(gt: GroundTruth, fit: Material, baselines: dict):
    fns = {GT: gt.brdf, FIT: material_brdf_fn(fit)}
    for name, m in baselines.items():
        fns[LABELS.get(name, name)] = baseline_brdf(m, fit.height, fit.width)
    return fns


def compare_lights(manifest: Manifest, fns: dict) -> tuple[dict, dict]:
    """Texel-space images of every method under the lights of ``manifest`` and their
    metrics against the ground truth."""
    imgs = {n: texel_radiance(manifest, f) for n, f in fns.items()}
    ref = imgs[GT]
    return imgs, {n: rep.stack_metrics(ref, im) for n, im in imgs.items() if n != GT}


def _subsample(manifest: Manifest, count: int, seed: int) -> Manifest:
    if len(manifest.images) <= count:
        return manifest
    idx = np.sort(np.random.default_rng(seed).choice(len(manifest.images), count, replace=False))
    return Manifest(manifest.camera, manifest.sample, [manifest.images[i] for i in idx])


# -- NDF figures and errors -------------------------------------------------------------------------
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
    from .partial import LUMINANCE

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
    out = {"all_bins": float(np.mean(rep.ndf_relative_l2(g, est, ref)))}
    obs = texel_masks(partial, "observed")
    un = ~obs
    some = un.any(axis=(-2, -1))
    out["observed_bins"] = float(np.mean(rep.ndf_relative_l2(g, est, ref, obs)))
    if some.any():
        out["unobserved_bins"] = float(np.mean(rep.ndf_relative_l2(g, est, ref, un)[some]))
        out["unobserved_bins_before_synthesis"] = float(np.mean(
            rep.ndf_relative_l2(g, partial.texel_ndfs(), ref, un)[some]))
    out["ks_rel_error"] = float(np.mean(np.abs(fit.ks - gt.ks)) / max(float(np.mean(gt.ks)), 1e-12))
    out["albedo_abs_error"] = float(np.mean(np.abs(fit.albedo - gt.albedo)))
    out["eta_abs_error"] = float(np.mean(np.abs(fit.eta - gt.eta)))
    return out


def _ndf_rows(gt: GroundTruth, fit: Material, partial: Material, ggx: Material | None, texels):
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


# -- the round trip ---------------------------------------------------------------------------------
class _Stages:
    """Timings of the stages, and a progress line per stage."""

    def __init__(self, progress: bool):
        self.progress = progress
        self.times = {}

    def __call__(self, name):
        stages = self

        class _T:
            def __enter__(self):
                if stages.progress:
                    print(f"[roundtrip] {name} ...", flush=True)
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                stages.times[name] = time.perf_counter() - self.t
                if stages.progress and exc[0] is None:
                    print(f"[roundtrip] {name}: {stages.times[name]:.1f} s", flush=True)
        return _T()


def run_roundtrip(gt_spec, out_dir, config: RoundTripConfig | None = None) -> dict:
    """The whole round trip; returns the summary that is also written to report.json."""
    config = config or RoundTripConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stage = _Stages(config.progress)
    summary: dict = {"ground_truth": str(gt_spec), "config": config.to_json()}

    with stage("ground truth"):
        gt = load_ground_truth(gt_spec, out / "ground_truth", config.texels)
        texels = (gt.material.width, gt.material.height) if gt.material is not None else config.texels
        manifest = capture_manifest(config, texels)
        fit_m, held_m = split_lights(manifest, config.heldout_every)
    summary["ground_truth_name"] = gt.name
    summary["lights"] = {"fit": len(fit_m.images), "held_out": len(held_m.images)}
    summary["texels"] = list(manifest.sample.texels)

    capture = out / "capture"
    with stage("capture"):
        key = capture_key(gt, fit_m, config)
        fit_m.provenance["roundtrip_key"] = key
        if not _prepare_capture_folder(capture, key):
            if config.capture == "mitsuba":
                if config.noise > 0:
                    raise ValueError("sensor noise is simulated by the closed-form capture only "
                                     "(use capture='closed-form' with noise)")
                mitsuba_capture(capture, fit_m, gt, config)
            elif config.capture == "closed-form":
                closed_form_capture(capture, fit_m, gt, config.noise, config.seed)
            else:
                raise ValueError(f"unknown capture mode {config.capture!r}")
        (out / "heldout").mkdir(exist_ok=True)
        held_m.save(out / "heldout")       # the held-out lights (no images: closed form)
    with stage("fit"):
        fit, partial, fit_stats = fit_capture(capture, out / "fit", progress=config.progress, lobes=config.lobes,
                                              pool_eta=config.pool_eta, dictionary=config.dictionary)
        partial.save(out / "partial")
    summary["fit"] = fit_stats
    with stage("baselines"):
        baselines = fit_baselines_to_capture(capture, config.baselines, progress=config.progress)
        bdir = out / "baselines"
        bsdfs_baseline, baseline_materials = {}, {}
        h, w = manifest.sample.texels[1], manifest.sample.texels[0]
        for name, m in baselines.items():
            if isinstance(m, AnisotropicGGX):
                baseline_materials[name] = m.to_material(h, w)
                baseline_materials[name].save(bdir / name)
                bsdfs_baseline[LABELS[name]] = {"type": "tabulated_microfacet", "filename": str((bdir / name).resolve())}
            else:
                WardMaps.from_baseline(m, h, w).save(bdir / name)
                bsdfs_baseline[LABELS[name]] = {"type": "ward", "filename": str((bdir / name).resolve())}
        summary["baselines"] = {n: {"rss_mean": float(np.mean(m.rss_)),
                                    **{k: float(np.median(v)) for k, v in m.params_.items() if v.ndim == 1}}
                                for n, m in baselines.items()}

    fns = _methods_brdf(gt, fit, baselines)
    figures = {"lights": [], "views": [], "ndf": [], "maps": []}
    with stage("held-out lights"):
        held_imgs, held_metrics = compare_lights(held_m, fns)
        _, train_metrics = compare_lights(_subsample(fit_m, len(held_m.images), config.seed), fns)
        summary["held_out_lights"] = held_metrics
        summary["fit_lights"] = train_metrics
        fig_dir = out / "figures"
        fig_dir.mkdir(exist_ok=True)
        ref = held_imgs[GT]
        for k in _showcase_lights(ref, 3):
            im = held_m.images[k]
            per = {n: rep.image_metrics(ref[k], v[k]) for n, v in held_imgs.items() if n != GT}
            p = rep.comparison_figure(fig_dir / f"heldout_light_{k:03d}.png",
                                      {n: v[k] for n, v in held_imgs.items()}, GT,
                                      f"held-out light {im.file} at {np.round(im.light_position * 1e3, 1).tolist()} mm "
                                      f"(texel space)", per)
            figures["lights"].append((p, f"Held-out light {im.file} (not used by any fit), radiance of "
                                         f"every texel; top: images with PSNR, bottom: |error| ×4."))

    if config.render:
        from .novel_views import VIEWS, object_mask, scene_xml, write_scene_assets

        views = config.views or VIEWS
        with stage("novel views"):
            assets = write_scene_assets(out / "scenes")
            bsdfs = {GT: gt.bsdf_dict(), FIT: {"type": "tabulated_microfacet",
                                               "filename": str((out / "fit").resolve())}, **bsdfs_baseline}
            for shape, light in views:
                for n, b in bsdfs.items():
                    if isinstance(b, dict):
                        scene_xml(out / "scenes" / f"{shape}_{light}_{_slug(n)}.xml", assets[shape], light, b,
                                  assets["envmap"], config.resolution,
                                  config.reference_spp if n == GT else config.spp)
            renders, floor = _render(bsdfs, assets, views, config)
            masks = {s: object_mask(assets[s], config.resolution) for s in {v[0] for v in views}}
            summary["views"], summary["views_noise_floor"] = {}, {}
            for (shape, light), imgs in renders.items():
                key = f"{shape} / {light}"
                ref = imgs[GT]
                metrics = {n: rep.image_metrics(ref, v, masks[shape]) for n, v in imgs.items() if n != GT}
                summary["views"][key] = metrics
                summary["views_noise_floor"][key] = rep.image_metrics(ref, floor[(shape, light)], masks[shape])
                rdir = out / "renders"
                rdir.mkdir(exist_ok=True)
                for n, v in imgs.items():
                    write_exr(rdir / f"{shape}_{light}_{_slug(n)}.exr", {"RGB": v})
                p = rep.comparison_figure(fig_dir / f"view_{shape}_{light}.png", imgs, GT,
                                          f"novel view: {shape} under {'the environment map' if light == 'envmap' else 'a point light'}",
                                          metrics)
                figures["views"].append((p, f"Novel view: the material on a {shape} under "
                                            f"{'the procedural environment map' if light == 'envmap' else 'a point light'}, "
                                            f"rendered in Mitsuba ({config.resolution}², {config.spp} spp, the ground "
                                            f"truth {config.reference_spp} spp); "
                                            f"top: ground truth, fit and baselines with PSNR (on the object's pixels); "
                                            f"bottom: |error| ×4."))

    with stage("figures"):
        centre = (h // 2, w // 2)
        cam = manifest.camera.position - manifest.sample.texel_positions()[centre]
        summary["brdf_slices"] = brdf_slices(fns, centre, float(np.arctan2(cam[1], cam[0])))
        elev = float(np.degrees(np.arctan2(cam[2], np.hypot(cam[0], cam[1]))))
        p = rep.brdf_slices_figure(fig_dir / "brdf_slices.png", summary["brdf_slices"], 90.0 - elev,
                                   f"BRDF slices at texel {list(centre)} (luminance)")
        figures["slices"] = [(p, "The BRDF (luminance) of the centre texel along two kinds of curve, in the "
                                 "plane of the rig's camera azimuth. Left: the mirror configuration "
                                 "θ_i = θ_o = θ, where the specular peak sits; the rig's camera sees it only "
                                 f"near θ = {90.0 - elev:.0f}° (dashed), elsewhere each model extrapolates "
                                 "with its own form (the microfacet models with 1/(4σ(i)σ(o)), Ward with "
                                 "1/√(cos θ_i cos θ_o)). Right: the plane of incidence at fixed θ_o over θ_i "
                                 "(negative: the mirror side).")]
        texs = chosen_texels(h, w, config.ndf_texels)
        ggx_mat = baseline_materials.get("ggx_aniso")
        p = rep.ndf_figure(fig_dir / "ndf_texels.png", fit.grid, _ndf_rows(gt, fit, partial, ggx_mat, texs),
                           "NDFs of chosen texels (projected hemisphere, log scale)")
        figures["ndf"].append((p, "NDF hemisphere plots (x = sin θ cos φ, y = sin θ sin φ, log colour "
                                  "scale per row): ground truth, the partial NDF with its unobserved bins "
                                  "hatched, the NDF completed by synthesis with the synthesised bins "
                                  "hatched, and the GGX baseline's NDF."))
        mats = {}
        if gt.material is not None:
            mats["ground truth"] = gt.material
        mats["fit"] = fit
        if ggx_mat is not None:
            mats["GGX baseline"] = ggx_mat
        p = rep.maps_figure(fig_dir / "maps.png", mats, "per-texel parameters")
        figures["maps"].append((p, "Maps of k_s, η, albedo, the anisotropy direction (hue: direction "
                                   "of the NDF's widest spread, 0→π; brightness: strength) and coverage "
                                   "(fraction of NDF bins observed) for the ground truth, the fit and the "
                                   "GGX baseline."))
        if gt.material is not None:
            summary["ndf_errors"] = ndf_errors(gt.material, fit, partial)
        summary["coverage_mean"] = float(np.mean(fit.coverage))
        # η near 1 makes F̂ = F/F(1; η) explode at grazing angles (novel views)
        summary["fit_eta"] = {"percentiles_5_50_95": np.percentile(fit.eta, [5, 50, 95]).tolist(),
                              "fraction_below_1.1": float(np.mean(fit.eta < 1.1))}
        summary["partial_coverage_mean"] = float(np.mean(partial.coverage))
        if "dictionary" in fit.provenance:
            summary["fit_dictionary"] = fit.provenance["dictionary"]
        table = {"held-out lights": {n: v["psnr"] for n, v in summary["held_out_lights"].items()}}
        for key, mm in summary.get("views", {}).items():
            table[key] = {n: v["psnr"] for n, v in mm.items()}
        p = rep.psnr_bar_figure(fig_dir / "psnr.png", table, f"PSNR against the ground truth: {gt.name}")
        figures["psnr"] = [(p, "PSNR (dB) of each method against the ground truth, per comparison.")]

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


def psnr_table(summary: dict) -> dict:
    """{method: {"held-out lights": dB, "<view>": dB, ..., "views mean": dB}}."""
    out = {}
    for n, v in summary["held_out_lights"].items():
        out.setdefault(n, {})["held-out lights"] = v["psnr"]
    for key, mm in summary.get("views", {}).items():
        for n, v in mm.items():
            out.setdefault(n, {})[key] = v["psnr"]
    for n, row in out.items():
        views = [v for k, v in row.items() if k != "held-out lights"]
        if views:
            row["views mean"] = float(np.mean(views))
    return out


def noise_floor_line(summary: dict) -> str:
    """The views' noise floor (see :func:`_render`) as one line of text; empty without views."""
    floor = summary.get("views_noise_floor")
    if not floor:
        return ""
    c = summary["config"]
    return (f"noise floor of the views (ground truth at {c['spp']} spp against its {c['reference_spp']}-spp "
            f"reference): " + ", ".join(f"{k} {v['psnr']:.1f}" for k, v in floor.items()))


def format_table(table: dict) -> str:
    """The summary table as aligned text (methods as rows)."""
    cols = list(dict.fromkeys(c for r in table.values() for c in r))
    w0 = max(len(n) for n in table) + 2
    head = "method".ljust(w0) + "".join(c.rjust(max(len(c), 8) + 2) for c in cols)
    lines = [head, "-" * len(head)]
    for n, r in table.items():
        lines.append(n.ljust(w0) + "".join((f"{r[c]:.2f}" if c in r else "–").rjust(max(len(c), 8) + 2)
                                           for c in cols))
    return "\n".join(lines)


def write_report(out: Path, summary: dict, figures: dict) -> None:
    """report.json and index.html in ``out``."""
    rep.write_json(out / "report.json", summary)
    table = summary["psnr_table"]
    cols = list(dict.fromkeys(c for r in table.values() for c in r))
    best = {c: max((r.get(c, -np.inf), n) for n, r in table.items())[1] for c in cols}
    intro = (f"<p>Ground truth: <code>{summary['ground_truth']}</code> ({summary['ground_truth_name']}); "
             f"{summary['texels'][0]}×{summary['texels'][1]} texels; {summary['lights']['fit']} lights fitted, "
             f"{summary['lights']['held_out']} held out. PSNR in dB (peak = the ground truth's maximum); "
             f"best per column: {', '.join(f'{c}: {b}' for c, b in best.items())}.</p>")
    sections = [("Summary: PSNR (dB) against the ground truth", intro + rep.html_table(table, cols)
                 , figures.get("psnr", []))]
    held = summary["held_out_lights"]
    cols = ["psnr", "psnr_min", "psnr_pooled", "rel_rmse", "ssim"]
    sections.append(("Held-out lights (texel space)",
                     rep.html_table(held, cols)
                     + "<p>For reference, the same metrics on an equal number of the lights the fits "
                       "used:</p>" + rep.html_table(summary["fit_lights"], cols),
                     figures["lights"]))
    if "views" in summary:
        rows = {f"{k}: {n}": v for k, mm in summary["views"].items() for n, v in mm.items()}
        rows.update({f"{k}: noise floor": v for k, v in summary["views_noise_floor"].items()})
        cfg = summary["config"]
        sections.append(("Novel views (Mitsuba)", rep.html_table(rows, ["psnr", "rel_rmse", "ssim"])
                         + f"<p>Noise floor: the ground truth rendered like the methods ({cfg['spp']} spp, "
                           f"their seed) against the reference ({cfg['reference_spp']} spp, its own seed). "
                           f"Differences between methods well above it are differences of the BSDFs, "
                           f"not of Monte Carlo noise.</p>", figures["views"]))
    nd = ""
    if "ndf_errors" in summary:
        nd = rep.html_table({"fit vs ground truth": summary["ndf_errors"]}, list(summary["ndf_errors"]))
    sections.append(("NDFs", nd, figures["ndf"]))
    sections.append(("BRDF slices", "", figures.get("slices", [])))
    eta = summary["fit_eta"]
    dic = summary.get("fit_dictionary")
    dic = ("" if dic is None else f" The fit is written as a dictionary of {dic['atoms']} canonical NDFs with a "
           f"per-texel index and rotation (fit --dictionary), {dic['relative_error']:.1%} relative error "
           f"against its per-texel tables.")
    sections.append(("Parameter maps", f"<p>Mean coverage of the fit {summary['coverage_mean']:.3f}; fitted η "
                     f"(5th/50th/95th percentile) {', '.join(f'{v:.3g}' for v in eta['percentiles_5_50_95'])}, "
                     f"{eta['fraction_below_1.1']:.0%} of the texels below 1.1 (where the normalised Fresnel "
                     f"term rises steeply towards grazing angles).{dic}</p>", figures["maps"]))
    tim = rep.html_table({"seconds": summary["timings_s"]}, list(summary["timings_s"]))
    sections.append(("Timings", tim, []))
    rep.write_html(out, f"Round trip: {summary['ground_truth_name']}", sections)
