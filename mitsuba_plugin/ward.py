"""The ``ward`` BSDF: the Ward (1992) baselines of method.md §7 with per-texel maps.

    f(x, i, o) = a_d(x)/π + ρ_s(x) exp(−tan²θ_h (cos²φ_h/α_u² + sin²φ_h/α_v²))
                              / (4π α_u α_v √(cos θ_i cos θ_o))

φ_h is measured from the shading tangent turned by the texel's angle ψ. The parameters
come from a Ward parameter folder (:class:`fitter.baselines.WardMaps`, property
``filename``), looked up at the nearest texel of uv exactly like ``tabulated_microfacet``.
The lobe is the Dr.Jit twin of :func:`fitter.baselines.ward_lobe` (the tests compare
them). Sampling mixes cosine-weighted diffuse with Ward's half-vector sampling
(Walter 2005, "Notes on the Ward BRDF"), whose density in h is
exp(−tan²θ_h (…)) / (π α_u α_v cos³θ_h).

This module must be (re)imported after a variant is selected, like :mod:`.bsdf`.
"""
from __future__ import annotations

import math
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

PLUGIN_NAME = "ward"
Flags = mi.BSDFFlags
GLOSSY = Flags.GlossyReflection | Flags.FrontSide | Flags.Anisotropic | Flags.SpatiallyVarying
DIFFUSE = Flags.DiffuseReflection | Flags.FrontSide | Flags.SpatiallyVarying


def _opaque(values, cls=mi.Float):
    a = cls(np.ascontiguousarray(values, dtype=np.float32).ravel())
    dr.make_opaque(a)
    return a


class Ward(mi.BSDF):
    """Per-texel anisotropic Ward BSDF read from a Ward parameter folder."""

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)
        from fitter.baselines import WardMaps  # numpy-only; keeps the plugin light

        if "filename" not in props:
            raise ValueError(f"{PLUGIN_NAME}: the 'filename' property (Ward parameter folder) is required")
        resolver = mi.file_resolver() if hasattr(mi, "file_resolver") else mi.Thread.thread().file_resolver()
        path = Path(str(resolver.resolve(str(props["filename"]))))
        self.filename = path
        self.set_maps(WardMaps.load(path))
        self.m_components = [GLOSSY, DIFFUSE]
        self.m_flags = GLOSSY | DIFFUSE

    def set_maps(self, maps) -> None:
        h, w = maps.angle.shape
        self.shape = (h, w)
        self.albedo = _opaque(maps.albedo)
        self.ks = _opaque(maps.ks)
        self.alpha_u = _opaque(maps.alpha_u)
        self.alpha_v = _opaque(maps.alpha_v)
        self.angle = _opaque(maps.angle)
        lum = np.array([0.2126, 0.7152, 0.0722])
        s, d = maps.ks @ lum, maps.albedo @ lum
        self.spec_weight = _opaque(np.where(s + d > 0, s / np.maximum(s + d, 1e-12), 1.0))
        self.width = dr.opaque(mi.UInt32, w)
        self.height = dr.opaque(mi.UInt32, h)
        self.width_f = dr.opaque(mi.Float, w)
        self.height_f = dr.opaque(mi.Float, h)

    def _params(self, si, active):
        u = si.uv.x - dr.floor(si.uv.x)
        v = si.uv.y - dr.floor(si.uv.y)
        col = dr.minimum(mi.UInt32(u * self.width_f), self.width - 1)
        row = dr.minimum(mi.UInt32(v * self.height_f), self.height - 1)
        t = row * self.width + col
        s, c = dr.sincos(dr.gather(mi.Float, self.angle, t, active))
        return dict(cos_rot=c, sin_rot=s,
                    au=dr.gather(mi.Float, self.alpha_u, t, active),
                    av=dr.gather(mi.Float, self.alpha_v, t, active),
                    ks=dr.gather(mi.Color3f, self.ks, t, active),
                    albedo=dr.gather(mi.Color3f, self.albedo, t, active),
                    w=dr.gather(mi.Float, self.spec_weight, t, active))

    @staticmethod
    def _half_vector_density(p, h):
        """exp(−tan²θ_h (cos²φ/α_u² + sin²φ/α_v²)) / (π α_u α_v cos³θ_h), φ in the lobe frame."""
        c, s = p["cos_rot"], p["sin_rot"]
        hx = c * h.x + s * h.y
        hy = c * h.y - s * h.x
        hz = dr.maximum(h.z, 1e-6)
        e = ((hx / p["au"]) ** 2 + (hy / p["av"]) ** 2) / (hz * hz)
        return dr.exp(-e) / (math.pi * p["au"] * p["av"] * hz * hz * hz)

    def _lobe_weight(self, ctx, p):
        has_spec = ctx.is_enabled(Flags.GlossyReflection, 0)
        has_diff = ctx.is_enabled(Flags.DiffuseReflection, 1)
        if has_spec and has_diff:
            return p["w"], True, True
        return mi.Float(1.0 if has_spec else 0.0), has_spec, has_diff

    def _eval_and_pdf(self, ctx, si, wo, active):
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        active = active & (cos_i > 0) & (cos_o > 0)
        p = self._params(si, active)
        w_spec, has_spec, has_diff = self._lobe_weight(ctx, p)
        h = dr.normalize(si.wi + wo)
        d_h = self._half_vector_density(p, h)
        value = mi.Color3f(0.0)
        if has_spec:
            hz = dr.maximum(h.z, 1e-6)
            value += p["ks"] * (d_h * hz * hz * hz / (4.0 * dr.sqrt(dr.maximum(cos_i * cos_o, 1e-12))))
        if has_diff:
            value += p["albedo"] * (1.0 / math.pi)
        value *= cos_o
        pdf = (w_spec * d_h / (4.0 * dr.abs(dr.dot(wo, h)))
               + (1.0 - w_spec) * mi.warp.square_to_cosine_hemisphere_pdf(wo))
        return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)[1]

    def eval_pdf(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs = dr.zeros(mi.BSDFSample3f)
        active = active & (mi.Frame3f.cos_theta(si.wi) > 0)
        p = self._params(si, active)
        w_spec, has_spec, has_diff = self._lobe_weight(ctx, p)
        if not (has_spec or has_diff):
            return bs, mi.Color3f(0.0)
        pick_spec = sample1 < w_spec
        u1 = dr.select(pick_spec, sample1 / dr.maximum(w_spec, 1e-12),
                       (sample1 - w_spec) / dr.maximum(1.0 - w_spec, 1e-12))
        # Walter (2005): φ_h from the aspect ratio, then tan²θ_h = −log u / (…)
        s_phi, c_phi = dr.sincos(2.0 * math.pi * sample2.y)
        phi = dr.atan2(p["av"] * s_phi, p["au"] * c_phi)
        sp, cp = dr.sincos(phi)
        tan2 = -dr.log(dr.maximum(1.0 - dr.minimum(u1, 0.99999994), 1e-30)) / (
            (cp / p["au"]) ** 2 + (sp / p["av"]) ** 2)
        cos_t = dr.rsqrt(1.0 + tan2)
        sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
        hl = mi.Vector3f(sin_t * cp, sin_t * sp, cos_t)
        c, s = p["cos_rot"], p["sin_rot"]
        h = mi.Vector3f(c * hl.x - s * hl.y, s * hl.x + c * hl.y, hl.z)
        wo = dr.select(pick_spec, mi.reflect(si.wi, h), mi.warp.square_to_cosine_hemisphere(sample2))
        value, pdf = self._eval_and_pdf(ctx, si, wo, active)
        active &= pdf > 0
        bs.wo = wo
        bs.pdf = pdf
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_spec, mi.UInt32(0), mi.UInt32(1))
        bs.sampled_type = dr.select(pick_spec, mi.UInt32(+Flags.GlossyReflection),
                                    mi.UInt32(+Flags.DiffuseReflection))
        return bs, dr.select(active, value / pdf, 0.0)

    def traverse(self, callback):
        nd = +mi.ParamFlags.NonDifferentiable
        for name in ("albedo", "ks", "alpha_u", "alpha_v", "angle"):
            callback.put(name, getattr(self, name), nd)

    def parameters_changed(self, keys=[]):
        for a in (self.albedo, self.ks, self.alpha_u, self.alpha_v, self.angle):
            dr.make_opaque(a)

    def to_string(self):
        return f"Ward[filename = \"{self.filename}\", texels = {self.shape[1]} x {self.shape[0]}]"


def register() -> None:
    mi.register_bsdf(PLUGIN_NAME, lambda props: Ward(props))
