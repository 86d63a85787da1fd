"""The ``reciprocal`` BSDF: the reciprocal part of a nested BSDF,

    f_r(i, o) = ½ (f(i, o) + f(o, i)).

A physical BRDF is reciprocal; measured data need not be (an RGL ``measured`` file is
tabulated per incident direction, and its grazing rows are what the instrument saw
there). Wrapping a measured BSDF in ``reciprocal`` gives the reciprocal material closest
to it, which is what a reciprocal model (``tabulated_microfacet``, GGX, Ward) can match
at best: the round trip's benchmark renders both to tell the two apart
(docs/roundtrip.md, "The measured materials are not reciprocal").

Parameters

=========  ======  ==============================================================
``nested``  BSDF    the BSDF made reciprocal (any reflecting BSDF, e.g. ``measured``)
=========  ======  ==============================================================

Sampling is the nested BSDF's; the weight is f_r cos θ_o / pdf, so the estimate is
unbiased wherever the nested pdf covers f_r.

This module must be (re)imported after a variant is selected, like :mod:`.bsdf`.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

PLUGIN_NAME = "reciprocal"


class Reciprocal(mi.BSDF):
    """½ (f(i, o) + f(o, i)) of the nested BSDF."""

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)
        nested = [props[k] for k in props.keys() if isinstance(props[k], mi.BSDF)]
        if len(nested) != 1:
            raise ValueError(f"{PLUGIN_NAME}: exactly one nested BSDF is required, got {len(nested)}")
        self.nested = nested[0]
        self.m_components = [self.nested.flags()]
        self.m_flags = self.nested.flags()

    def _swapped(self, ctx, si, wo, active):
        """f(o, i) cos θ_o: the nested BSDF seen from ``wo`` and lit from ``si.wi``."""
        sw = mi.SurfaceInteraction3f(si)
        sw.wi = wo
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        value = self.nested.eval(ctx, sw, si.wi, active)        # f(o, i) cos θ_i
        return dr.select(cos_i > 0, value * cos_o / dr.maximum(cos_i, 1e-8), 0.0)

    def eval(self, ctx, si, wo, active=True):
        return 0.5 * (self.nested.eval(ctx, si, wo, active) + self._swapped(ctx, si, wo, active))

    def pdf(self, ctx, si, wo, active=True):
        return self.nested.pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        value, pdf = self.nested.eval_pdf(ctx, si, wo, active)
        return 0.5 * (value + self._swapped(ctx, si, wo, active)), pdf

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs, weight = self.nested.sample(ctx, si, sample1, sample2, active)
        swapped = self._swapped(ctx, si, bs.wo, active) / dr.maximum(bs.pdf, 1e-30)
        return bs, dr.select(bs.pdf > 0, 0.5 * (weight + swapped), 0.0)

    def traverse(self, callback):
        callback.put("nested", self.nested, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return f"Reciprocal[nested = {self.nested}]"


def register() -> None:
    """Register ``reciprocal`` with Mitsuba for the current variant."""
    mi.register_bsdf(PLUGIN_NAME, lambda props: Reciprocal(props))
