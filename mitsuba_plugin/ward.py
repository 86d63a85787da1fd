"""The ``ward`` BSDF: the Ward (1992) baselines of docs/method.md §7 with per-texel maps.

    f(x, i, o) = a_d(x)/π + ρ_s(x) exp(−tan²θ_h (cos²φ_h/α_u² + sin²φ_h/α_v²))
                              / (4π α_u α_v √(cos θ_i cos θ_o))

φ_h is measured from the shading tangent turned by the texel's angle ψ. The parameters
come from a Ward parameter folder (:class:`microfacet.ward_maps.WardMaps`, property
``filename``), looked up at the nearest texel of uv exactly like ``tabulated_microfacet``.
The lobe and the half-vector density are :mod:`microfacet.ops`' (``ward_specular``,
``ward_half_vector_density``), which :func:`fitter.baselines.ward_lobe` uses too. Sampling mixes cosine-weighted diffuse with Ward's half-vector sampling
(Walter 2005, "Notes on the Ward BRDF"), whose density in h is
exp(−tan²θ_h (…)) / (π α_u α_v cos³θ_h).

This module must be (re)imported after a variant is selected, like :mod:`.bsdf`.
"""
from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import mitsuba as mi

from microfacet import ops
from microfacet.ward_maps import WardMaps

from .bsdf import DR
from .texel_bsdf import TexelMixtureBSDF, opaque_float, specular_weight

PLUGIN_NAME = "ward"


class Ward(TexelMixtureBSDF):
    """Per-texel anisotropic Ward BSDF read from a Ward parameter folder."""

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)

        if "filename" not in props:
            raise ValueError(f"{PLUGIN_NAME}: the 'filename' property (Ward parameter folder) is required")
        resolver = mi.file_resolver() if hasattr(mi, "file_resolver") else mi.Thread.thread().file_resolver()
        path = Path(str(resolver.resolve(str(props["filename"]))))
        self.filename = path
        self.set_maps(WardMaps.load(path))
        self._init_flags()

    def set_maps(self, maps) -> None:
        h, w = maps.angle.shape
        self.shape = (h, w)
        self.albedo = opaque_float(maps.albedo)
        self.ks = opaque_float(maps.ks)
        self.alpha_u = opaque_float(maps.alpha_u)
        self.alpha_v = opaque_float(maps.alpha_v)
        self.angle = opaque_float(maps.angle)
        self._update_mixture()
        self._set_texel_grid(w, h)

    def _update_mixture(self) -> None:
        """Per-texel probability of sampling the specular lobe, from k_s and albedo."""
        self.spec_weight = opaque_float(specular_weight(self.ks.numpy().reshape(-1, 3),
                                                        self.albedo.numpy().reshape(-1, 3)))

    def _texel_params(self, si, active):
        t = self._texel(si.uv)
        s, c = dr.sincos(dr.gather(mi.Float, self.angle, t, active))
        return dict(cos_rot=c, sin_rot=s,
                    au=dr.gather(mi.Float, self.alpha_u, t, active),
                    av=dr.gather(mi.Float, self.alpha_v, t, active),
                    ks=dr.gather(mi.Color3f, self.ks, t, active),
                    albedo=dr.gather(mi.Color3f, self.albedo, t, active),
                    spec_weight=dr.gather(mi.Float, self.spec_weight, t, active))

    @staticmethod
    def _half_vector_density(p, h):
        """Ward's half-vector pdf (microfacet.ops.ward_half_vector_density), lobe frame."""
        hl = TexelMixtureBSDF._to_canonical(p, h)
        return ops.ward_half_vector_density(DR, hl.x, hl.y, hl.z, p["au"], p["av"])

    def _eval_and_pdf(self, ctx, si, wo, active, p=None):
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        active = active & (cos_i > 0) & (cos_o > 0)
        p = self._texel_params(si, active) if p is None else p
        w_spec, has_spec, has_diff = self._lobe_weight(ctx, p)
        h = dr.normalize(si.wi + wo)
        d_h = self._half_vector_density(p, h)
        value = mi.Color3f(0.0)
        if has_spec:
            hl = TexelMixtureBSDF._to_canonical(p, h)
            value += p["ks"] * ops.ward_specular(DR, hl.x, hl.y, hl.z, cos_i, cos_o, p["au"], p["av"])
        if has_diff:
            value += ops.diffuse_brdf(p["albedo"])
        value *= cos_o
        pdf = self._mixture_pdf(w_spec, d_h, wo, h)
        return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

    def _sample_half_vector(self, p, u, sample2, active):
        """Walter (2005): φ_h from the aspect ratio, then tan²θ_h = −log u / (…)."""
        s_phi, c_phi = dr.sincos(2.0 * math.pi * sample2.y)
        phi = dr.atan2(p["av"] * s_phi, p["au"] * c_phi)
        sp, cp = dr.sincos(phi)
        tan2 = -dr.log(dr.maximum(1.0 - u, 1e-30)) / ((cp / p["au"]) ** 2 + (sp / p["av"]) ** 2)
        cos_t = dr.rsqrt(1.0 + tan2)
        sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
        return self._from_canonical(p, mi.Vector3f(sin_t * cp, sin_t * sp, cos_t))

    def traverse(self, callback):
        nd = +mi.ParamFlags.NonDifferentiable
        for name in ("albedo", "ks", "alpha_u", "alpha_v", "angle"):
            callback.put(name, getattr(self, name), nd)

    def parameters_changed(self, keys=[]):
        if not keys or "ks" in keys or "albedo" in keys:
            self._update_mixture()
        for a in (self.albedo, self.ks, self.alpha_u, self.alpha_v, self.angle):
            dr.make_opaque(a)

    def to_string(self):
        return f"Ward[filename = \"{self.filename}\", texels = {self.shape[1]} x {self.shape[0]}]"


def register() -> None:
    mi.register_bsdf(PLUGIN_NAME, lambda props: Ward(props))
