"""The known material of a round trip: a material folder, a recipe for
:func:`microfacet.procedural.tabulate_material` (JSON, like ``scenes/default_gt.json``), a
Mitsuba BSDF file such as an RGL ``.bsdf`` (rendered with ``measured``) or a Mitsuba XML
file holding one BSDF; and its BRDF, evaluated in the texel frame."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microfacet.errors import FormatError
from microfacet.material import Material
from microfacet.ops import LUMINANCE
from microfacet.reference import material_brdf_fn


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


#: The bands of :func:`reciprocity`: the polar angle of the second direction (degrees);
#: the first is within 60° of the normal, where the rig's cameras and most lights are.
RECIPROCITY_BANDS = ((0.0, 60.0), (60.0, 75.0), (75.0, 89.0))


def reciprocity(gt: GroundTruth, pairs: int = 20000, seed: int = 0) -> dict:
    """How far the ground truth is from reciprocal, at its centre texel: for random pairs
    of a direction a within 60° of the normal and b in each band of RECIPROCITY_BANDS,
    the median of |f(a, b) − f(b, a)| / (f(a, b) + f(b, a)) (luminance; f(light, camera))
    and the median of f(a, b) / f(b, a), the camera in the band over the light there.
    Every model fitted here is reciprocal, so a view from the band is predicted from the
    swapped configuration, which the rig may have seen (docs/roundtrip.md, "The measured
    materials are not reciprocal")."""
    rng = np.random.default_rng(seed)
    w, h = (gt.material.width, gt.material.height) if gt.material is not None else (1, 1)
    rows, cols = np.full(pairs, h // 2), np.full(pairs, w // 2)

    def directions(lo, hi):
        c = rng.uniform(np.cos(np.radians(hi)), np.cos(np.radians(lo)), pairs)
        p = rng.uniform(0.0, 2.0 * np.pi, pairs)
        s = np.sqrt(1.0 - c * c)
        return np.stack([s * np.cos(p), s * np.sin(p), c], -1)

    out = {}
    for lo, hi in RECIPROCITY_BANDS:
        a, b = directions(0.0, 60.0), directions(lo, hi)
        f_ab = gt.brdf(rows, cols, a[None], b)[0] @ LUMINANCE     # light a, camera b
        f_ba = gt.brdf(rows, cols, b[None], a)[0] @ LUMINANCE
        both = (f_ab > 0) & (f_ba > 0)
        out[f"{lo:.0f}-{hi:.0f}"] = {
            "asymmetry": float(np.median(np.abs(f_ab - f_ba) / np.maximum(f_ab + f_ba, 1e-300))),
            "camera_over_light": float(np.median(f_ab[both] / f_ba[both])) if both.any() else float("nan")}
    return out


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
