"""Helpers for the plugin tests: materials on disk and Dr.Jit batches."""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from microfacet import Material, ops
from microfacet.analytic import make_ndf
from microfacet.grid import DEFAULT_GRID, spherical_to_vector
from microfacet.procedural import tabulate_material


def save(material: Material, folder) -> str:
    material.save(folder)
    return str(folder)


def mixed_material(folder) -> str:
    """3 × 2 texels, three NDF tables, assorted rotations, k_s, η and albedo."""
    g = DEFAULT_GRID
    tables = np.stack([g.tabulate(make_ndf("ggx", 0.3, 0.08)),
                       g.tabulate(make_ndf("satin2", 0.1, 0.3)),
                       g.tabulate(make_ndf("velvet", 0.4, 0.4))])
    m = Material(grid=g, ndf=tables,
                 ndf_index=np.array([[0, 1, 2], [2, 0, 1]]),
                 rotation=np.radians([[0.0, 30.0, 75.0], [200.0, 123.0, 300.0]]),
                 ks=np.array([[[0.04] * 3, [0.5, 0.3, 0.1], [0.2] * 3],
                              [[0.9, 0.8, 0.6], [0.05] * 3, [0.3, 0.3, 0.5]]]),
                 eta=np.array([[1.5, 2.0, 1.2], [4.0, 1.5, 1.33]]),
                 albedo=np.array([[[0.0] * 3, [0.3, 0.1, 0.05], [0.5] * 3],
                                  [[0.1] * 3, [0.0] * 3, [0.2, 0.6, 0.2]]]))
    return save(m, folder)


def texel_uv(material_folder, row, col):
    m = Material.load(material_folder)
    return [(col + 0.5) / m.width, (row + 0.5) / m.height]


def load_bsdf(folder):
    return mi.load_dict({"type": "tabulated_microfacet", "filename": str(folder)})


def direction(theta_deg, phi_deg=0.0):
    return spherical_to_vector(np.radians(theta_deg), np.radians(phi_deg)).tolist()


def make_si(n, wi, uv=(0.5, 0.5)):
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = wi if isinstance(wi, mi.Vector3f) else mi.Vector3f(*wi)
    si.uv = mi.Point2f(*uv) if not isinstance(uv, mi.Point2f) else uv
    return si


def to_vec(a: np.ndarray) -> mi.Vector3f:
    return mi.Vector3f(*[mi.Float(a[:, k].astype(np.float32)) for k in range(3)])


def ggx_like_roughconductor(folder, au, av, eta=1.5, **kw) -> str:
    """Tabulated GGX with k_s = F(1; η): the same BRDF as roughconductor(eta, k=0)."""
    ks = float(ops.fresnel_dielectric(ops.NP, 1.0, eta))
    return save(tabulate_material("ggx", au, av, eta=eta, ks=ks, **kw), folder)


def kernel_hashes(fn) -> set:
    """Hashes of the JIT kernels launched while running ``fn``. Equal hashes mean the
    same compiled kernel (memory or disk cache); a new hash means a recompilation."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()  # clear
    fn()
    hist = dr.kernel_history([dr.KernelType.JIT])
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    return {k["hash"] for k in hist}


#: The non-reciprocal test BSDF's f(i, o) = (C0 + C1 cos θ_o) / π (o the light).
CAMERA_WEIGHTED_C0, CAMERA_WEIGHTED_C1 = 0.2, 0.6


class _CameraWeighted(mi.BSDF):
    """f(i, o) = (C0 + C1 cos θ_o) / π (o the light direction ``wo``), cosine-sampled:
    not reciprocal."""

    def __init__(self, props):
        mi.BSDF.__init__(self, props)
        self.m_components = [mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide]
        self.m_flags = self.m_components[0]

    def _f(self, si, wo):
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        return dr.select((cos_i > 0) & (cos_o > 0),
                         (CAMERA_WEIGHTED_C0 + CAMERA_WEIGHTED_C1 * cos_o) / dr.pi, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return mi.Color3f(self._f(si, wo) * dr.maximum(mi.Frame3f.cos_theta(wo), 0.0))

    def pdf(self, ctx, si, wo, active=True):
        return mi.warp.square_to_cosine_hemisphere_pdf(wo)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
        bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
        bs.eta = 1.0
        bs.sampled_type = +mi.BSDFFlags.DiffuseReflection
        return bs, mi.Color3f(self._f(si, bs.wo) * dr.pi)      # f cos / pdf

    def to_string(self):
        return "CameraWeighted"


def camera_weighted_bsdf() -> dict:
    """The non-reciprocal test BSDF registered (``test_camera_weighted``) for the current
    variant; its dictionary."""
    mi.register_bsdf("test_camera_weighted", lambda props: _CameraWeighted(props))
    return {"type": "test_camera_weighted"}
