"""What the per-texel BSDFs of this package share: nearest-texel lookup in uv, the
rotation of the shading frame by a per-texel angle, and the mixture of one glossy lobe
(component 0) with a Lambertian lobe (component 1) for sampling.

Subclasses provide ``_texel_params(si, active)`` (a dict with at least ``cos_rot``,
``sin_rot`` and ``spec_weight``), ``_sample_half_vector(p, u, sample2, active)`` and
``_eval_and_pdf(ctx, si, wo, active, p=None)`` (``p``: the texel's parameters, if already
gathered). Like the subclasses, this module must be
(re)imported after a variant is selected (:func:`mitsuba_plugin.set_variant`).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from microfacet.ops import LUMINANCE

Flags = mi.BSDFFlags
GLOSSY = Flags.GlossyReflection | Flags.FrontSide | Flags.Anisotropic | Flags.SpatiallyVarying
DIFFUSE = Flags.DiffuseReflection | Flags.FrontSide | Flags.SpatiallyVarying


def opaque_float(values) -> mi.Float:
    """A flat device array that never becomes a kernel literal (no recompilation)."""
    a = mi.Float(np.ascontiguousarray(values, dtype=np.float32).ravel())
    dr.make_opaque(a)
    return a


def specular_weight(ks, albedo) -> np.ndarray:
    """Probability of sampling the glossy lobe: lum(k_s) / (lum(k_s) + lum(a_d))."""
    s, d = np.asarray(ks) @ LUMINANCE, np.asarray(albedo) @ LUMINANCE
    return np.where(s + d > 0, s / np.maximum(s + d, 1e-12), 1.0).ravel()


class TexelMixtureBSDF(mi.BSDF):
    """Base of ``tabulated_microfacet`` and ``ward``."""

    def _init_flags(self):
        self.m_components = [GLOSSY, DIFFUSE]
        self.m_flags = GLOSSY | DIFFUSE

    def _set_texel_grid(self, width: int, height: int) -> None:
        self.width = dr.opaque(mi.UInt32, width)
        self.height = dr.opaque(mi.UInt32, height)
        self.width_f = dr.opaque(mi.Float, width)
        self.height_f = dr.opaque(mi.Float, height)

    def _texel(self, uv: mi.Point2f) -> mi.UInt32:
        """Nearest texel of uv, repeating outside [0, 1)²: col = ⌊uW⌋, row = ⌊vH⌋."""
        u = uv.x - dr.floor(uv.x)
        v = uv.y - dr.floor(uv.y)
        col = dr.minimum(mi.UInt32(u * self.width_f), self.width - 1)
        row = dr.minimum(mi.UInt32(v * self.height_f), self.height - 1)
        return row * self.width + col

    @staticmethod
    def _to_canonical(p, v):
        """R_z(−angle) v: from the shading frame into the texel's lobe frame."""
        c, s = p["cos_rot"], p["sin_rot"]
        return mi.Vector3f(c * v.x + s * v.y, c * v.y - s * v.x, v.z)

    @staticmethod
    def _from_canonical(p, v):
        c, s = p["cos_rot"], p["sin_rot"]
        return mi.Vector3f(c * v.x - s * v.y, s * v.x + c * v.y, v.z)

    @staticmethod
    def _lobe_weight(ctx, p):
        """(probability of the glossy lobe, glossy enabled, diffuse enabled)."""
        has_spec = ctx.is_enabled(Flags.GlossyReflection, 0)
        has_diff = ctx.is_enabled(Flags.DiffuseReflection, 1)
        if has_spec and has_diff:
            return p["spec_weight"], True, True
        return mi.Float(1.0 if has_spec else 0.0), has_spec, has_diff

    @staticmethod
    def _mixture_pdf(w_spec, pdf_h, wo, h):
        """w · pdf_h / (4 |o·h|) + (1 − w) · cos θ_o / π (the reflection Jacobian)."""
        return (w_spec * pdf_h / (4.0 * dr.abs(dr.dot(wo, h)))
                + (1.0 - w_spec) * mi.warp.square_to_cosine_hemisphere_pdf(wo))

    def eval(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)[1]

    def eval_pdf(self, ctx, si, wo, active=True):
        return self._eval_and_pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs = dr.zeros(mi.BSDFSample3f)
        active = active & (mi.Frame3f.cos_theta(si.wi) > 0)
        p = self._texel_params(si, active)
        w_spec, has_spec, has_diff = self._lobe_weight(ctx, p)
        if not (has_spec or has_diff):
            return bs, mi.Color3f(0.0)

        pick_spec = sample1 < w_spec
        u = dr.select(pick_spec, sample1 / dr.maximum(w_spec, 1e-12),
                      (sample1 - w_spec) / dr.maximum(1.0 - w_spec, 1e-12))
        h = self._sample_half_vector(p, dr.minimum(u, 0.99999994), sample2, active & pick_spec)
        wo = dr.select(pick_spec, mi.reflect(si.wi, h),
                       mi.warp.square_to_cosine_hemisphere(sample2))

        value, pdf = self._eval_and_pdf(ctx, si, wo, active, p)   # the same texel: gather once
        active &= pdf > 0
        bs.wo = wo
        bs.pdf = pdf
        bs.eta = 1.0
        bs.sampled_component = dr.select(pick_spec, mi.UInt32(0), mi.UInt32(1))
        bs.sampled_type = dr.select(pick_spec, mi.UInt32(+Flags.GlossyReflection),
                                    mi.UInt32(+Flags.DiffuseReflection))
        return bs, dr.select(active, value / pdf, 0.0)
