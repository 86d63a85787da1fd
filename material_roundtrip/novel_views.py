"""Novel views for the round trip (issue 6): the material on a sphere and on a draped
cloth, under a procedural environment map and under a point light, rendered in
Mitsuba 3 (``llvm_ad_rgb``). Everything is generated here with numpy, nothing is
downloaded: :func:`write_scene_assets` writes the meshes (PLY) and the environment map
(EXR) into a folder, :func:`scene_xml` writes scene files that ``fit-material render``
renders, and :func:`render_views` renders every view for several BSDFs.

The scenes are y-up (Mitsuba's ``envmap`` convention). Mesh uv follows the material's
texel convention (col = floor(u W), row = floor(v H)); the shading tangent is dp/du,
so the material's s axis runs along u on the mesh (docs/method.md §1).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microfacet.exr import write_exr
from microfacet.files import write_atomic, write_text_atomic

#: The views of the report: (shape, lighting).
VIEWS = (("sphere", "envmap"), ("sphere", "point"), ("cloth", "envmap"), ("cloth", "point"))

#: One camera per shape, framing it whole.
CAMERAS = {"sphere": dict(origin=(0.0, 1.3, 3.6), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov=36.0),
           "cloth": dict(origin=(0.0, 2.9, 4.2), target=(0.0, -0.05, 0.0), up=(0.0, 1.0, 0.0), fov=40.0)}
#: The point light alone, no ambient term: its images are then exact up to the pixel
#: filter, so the point-light views compare BSDFs without Monte Carlo noise.
POINT_LIGHT = dict(position=(2.2, 3.0, 2.6), intensity=14.0)
#: Direct illumination with multiple importance sampling of the emitter and the BSDF
#: (Mitsuba's defaults). Sampling the emitter alone leaves a glossy BSDF under the
#: environment map so noisy that two 64-spp renders of the same material differ by
#: 28 dB, which swamps the differences between models. The reference is rendered with
#: more samples and its own seed (roundtrip), so no method's noise is correlated with it.
INTEGRATOR = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1}


# -- procedural geometry -----------------------------------------------------------------
@dataclass
class TriangleMesh:
    positions: np.ndarray  # (V, 3)
    normals: np.ndarray    # (V, 3)
    uvs: np.ndarray        # (V, 2)
    faces: np.ndarray      # (F, 3) int


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per quad of a (nv+1) × (nu+1) vertex grid, counter-clockwise."""
    i, j = np.mgrid[0:nv, 0:nu]
    a = (i * (nu + 1) + j).ravel()
    b, c, d = a + 1, a + nu + 1, a + nu + 2
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)


def _vertex_normals(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (smooth shading)."""
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def uv_sphere(radius: float = 1.0, n_u: int = 96, n_v: int = 48, uv_repeat: float = 1.0) -> TriangleMesh:
    """A sphere with u = φ/2π around the y axis and v = θ/π from the top pole, so the
    tangent dp/du runs along the parallels."""
    u = np.linspace(0.0, 1.0, n_u + 1)
    v = np.linspace(0.0, 1.0, n_v + 1)
    uu, vv = np.meshgrid(u, v)
    th, ph = np.pi * vv, 2.0 * np.pi * uu
    n = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1).reshape(-1, 3)
    uvs = np.stack([uu, vv], -1).reshape(-1, 2) * uv_repeat
    return TriangleMesh(radius * n, n, uvs, _grid_faces(n_u, n_v))


def draped_cloth(n: int = 96, size: float = 2.6, uv_repeat: float = 1.0) -> TriangleMesh:
    """A square cloth draped over a round support: a dome that falls off into radial
    folds whose amplitude grows towards the hem (a height field y(x, z))."""
    s = np.linspace(0.0, 1.0, n + 1)
    uu, vv = np.meshgrid(s, s)
    x, z = (uu - 0.5) * size, (vv - 0.5) * size
    r = np.hypot(x, z)
    phi = np.arctan2(z, x)
    dome = 0.75 * np.exp(-(r / 0.75) ** 2)
    hem = np.clip((r - 0.35) / 0.9, 0.0, 1.0) ** 1.5
    folds = 0.16 * hem * np.sin(7.0 * phi + 2.0 * r)
    y = dome + folds - 0.45 * hem
    p = np.stack([x, y, z], -1).reshape(-1, 3)
    faces = _grid_faces(n, n)
    return TriangleMesh(p, _vertex_normals(p, faces), np.stack([uu, vv], -1).reshape(-1, 2) * uv_repeat,
                        faces)


def write_ply(path, mesh: TriangleMesh) -> Path:
    """Binary little-endian PLY with positions, normals and uv (Mitsuba's ``ply``)."""
    path = Path(path)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(mesh.positions)}\n"
              + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz", "u", "v"))
              + f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.concatenate([mesh.positions, mesh.normals, mesh.uvs], 1).astype("<f4")
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = mesh.faces
    return write_atomic(path, lambda f: f.write(header.encode("ascii") + verts.tobytes() + faces.tobytes()))


# -- the procedural environment map ---------------------------------------------------------
def _envmap_directions(width: int, height: int) -> np.ndarray:
    """World directions of lat-long pixel centres in Mitsuba's ``envmap`` convention:
    u = atan2(x, −z)/2π, v = acos(y)/π."""
    th = (np.arange(height) + 0.5) / height * np.pi
    ph = (np.arange(width) + 0.5) / width * 2.0 * np.pi
    t, p = np.meshgrid(th, ph, indexing="ij")
    return np.stack([np.sin(t) * np.sin(p), np.cos(t), -np.sin(t) * np.cos(p)], -1)


def environment_map(width: int = 256, height: int = 128) -> np.ndarray:
    """A studio-like sky (H, W, 3), linear radiance: a blue-to-warm gradient sky, a
    dark ground, a small sun and three rectangular soft boxes. The boxes give long
    straight reflections, so anisotropic highlights show their direction."""
    d = _envmap_directions(width, height)
    y = d[..., 1]
    sky = np.where(y[..., None] > 0,
                   (1 - y[..., None]) * np.array([0.9, 0.75, 0.6]) + y[..., None] * np.array([0.25, 0.4, 0.8]),
                   np.array([0.12, 0.1, 0.08]) * (1 + 0.5 * y[..., None]))
    img = 0.6 * sky
    sun = np.array([0.45, 0.6, 0.66])
    sun = sun / np.linalg.norm(sun)
    img += np.array([40.0, 36.0, 30.0]) * (d @ sun > np.cos(np.radians(3.0)))[..., None]
    for az, el, w, h, rgb in ((-50, 20, 22, 40, (6.0, 6.0, 6.0)), (35, 10, 14, 28, (2.0, 3.0, 5.0)),
                              (160, 35, 40, 12, (5.0, 4.0, 2.5))):
        phi = np.degrees(np.arctan2(d[..., 0], d[..., 2]))      # azimuth from +z (the camera side)
        ele = np.degrees(np.arcsin(np.clip(y, -1, 1)))
        dphi = (phi - az + 180.0) % 360.0 - 180.0
        box = (np.abs(dphi) < w / 2) & (np.abs(ele - el) < h / 2)
        img = np.where(box[..., None], np.asarray(rgb), img)
    return img.astype(np.float32)


def write_scene_assets(folder) -> dict[str, Path]:
    """Write sphere.ply, cloth.ply and envmap.exr into ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"sphere": write_ply(folder / "sphere.ply", uv_sphere()),
             "cloth": write_ply(folder / "cloth.ply", draped_cloth()),
             "envmap": folder / "envmap.exr"}
    write_exr(paths["envmap"], {"RGB": environment_map()})
    return paths


# -- scenes --------------------------------------------------------------------------------
def _camera(shape_file) -> dict:
    """The camera of a shape file (by its name: sphere or cloth; others get the sphere's)."""
    return CAMERAS.get(Path(shape_file).stem, CAMERAS["sphere"])


class LookAt(tuple):
    """A camera transform (origin, target, up) in a scene description: Mitsuba's
    ``ScalarTransform4f().look_at`` in a dictionary, ``<lookat>`` in XML."""


def _scene(shape_file, lighting: str, bsdf: dict, envmap_file, resolution: int, spp: int) -> dict:
    """The scene of one view and one BSDF as a plain description (Mitsuba's dictionary
    layout, with the camera as a :class:`LookAt`), which :func:`scene_dict` and
    :func:`scene_xml` write out."""
    c = _camera(shape_file)
    scene = {
        "type": "scene",
        "integrator": dict(INTEGRATOR),
        "sensor": {"type": "perspective", "fov": float(c["fov"]),
                   "to_world": LookAt((c["origin"], c["target"], c["up"])),
                   "sampler": {"type": "independent", "sample_count": spp},
                   "film": {"type": "hdrfilm", "width": resolution, "height": resolution,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
        "object": {"type": "ply", "filename": str(shape_file), "bsdf": bsdf},
    }
    if lighting == "envmap":
        scene["light"] = {"type": "envmap", "filename": str(envmap_file)}
    elif lighting == "point":
        scene["light"] = {"type": "point", "position": tuple(POINT_LIGHT["position"]),
                          "intensity": {"type": "rgb", "value": POINT_LIGHT["intensity"]}}
    else:
        raise ValueError(f"unknown lighting {lighting!r}")
    return scene


def scene_dict(shape_file, lighting: str, bsdf: dict, envmap_file=None, resolution: int = 128,
               spp: int = 64) -> dict:
    """A Mitsuba scene dictionary for one view and one BSDF (``bsdf``: a dictionary or
    a loaded BSDF)."""
    import mitsuba as mi

    scene = _scene(shape_file, lighting, bsdf, envmap_file, resolution, spp)
    origin, target, up = scene["sensor"]["to_world"]
    scene["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up)
    return scene


#: XML tag of each plugin entry of the description (the rest take their key's plugin type).
_XML_TAGS = {"object": "shape", "light": "emitter"}


def _xml(key: str, value, indent: str, rel) -> str:
    """One entry of a scene description as Mitsuba 3 XML; ``rel`` rewrites file names."""
    if isinstance(value, LookAt):
        o, t, u = (", ".join(map(str, v)) for v in value)
        return (f'{indent}<transform name="{key}">\n{indent}  <lookat origin="{o}" target="{t}" up="{u}"/>\n'
                f'{indent}</transform>\n')
    if isinstance(value, dict) and value.get("type") == "rgb":
        return f'{indent}<rgb name="{key}" value="{value["value"]}"/>\n'
    if isinstance(value, dict):
        tag, body = _XML_TAGS.get(key, key), "".join(_xml(k, v, indent + "  ", rel)
                                                     for k, v in value.items() if k != "type")
        if not body:
            return f'{indent}<{tag} type="{value["type"]}"/>\n'
        return f'{indent}<{tag} type="{value["type"]}">\n{body}{indent}</{tag}>\n'
    if isinstance(value, tuple):
        return f'{indent}<point name="{key}" value="{", ".join(map(str, value))}"/>\n'
    kind = "boolean" if isinstance(value, bool) else "integer" if isinstance(value, int) else \
        "float" if isinstance(value, float) else "string"
    if key == "filename":
        value = rel(value)
    return f'{indent}<{kind} name="{key}" value="{str(value).lower() if kind == "boolean" else value}"/>\n'


def scene_xml(path, shape_file, lighting: str, bsdf: dict, envmap_file=None,
              resolution: int = 128, spp: int = 64) -> Path:
    """The scene of :func:`scene_dict`, as an XML file for ``fit-material render``.

    ``bsdf`` holds plain properties only (``{"type": "tabulated_microfacet",
    "filename": ...}``); file names are written relative to the XML file.
    """
    path = Path(path)

    def rel(p):
        return os.path.relpath(Path(p).resolve(), path.parent.resolve())

    scene = _scene(shape_file, lighting, bsdf, envmap_file, resolution, spp)
    body = "".join(_xml(k, v, "  ", rel) for k, v in scene.items() if k != "type")
    return write_text_atomic(path, f'<scene version="3.0.0">\n{body}</scene>\n')


def object_mask(shape_file, resolution: int = 128) -> np.ndarray:
    """Pixels (H, W) where the camera sees the shape (a depth AOV > 0): the metrics of
    the views are computed there, not on the background, which every method shares."""
    import mitsuba as mi

    import mitsuba_plugin  # noqa: F401

    scene = scene_dict(shape_file, "point", {"type": "diffuse"}, resolution=resolution, spp=4)
    scene["integrator"] = {"type": "aov", "aovs": "dd.y:depth"}
    img = np.array(mi.render(mi.load_dict(scene), spp=4))
    return img[..., -1] > 0


def render_views(bsdfs: dict[str, dict], assets: dict[str, Path], views=VIEWS,
                 resolution: int = 128, spp: int = 64, seed: int = 0, progress=None) -> dict:
    """Render every (shape, lighting) view for every named BSDF dictionary.

    Returns {(shape, lighting): {name: (H, W, 3) float32 linear RGB}}. The same seed is
    used for every BSDF, so the Monte Carlo noise of identical materials cancels in the
    error images.
    """
    import mitsuba as mi

    import mitsuba_plugin  # noqa: F401  (registers tabulated_microfacet and ward)
    out = {}
    for shape, lighting in views:
        out[(shape, lighting)] = {}
        for name, bsdf in bsdfs.items():
            scene = mi.load_dict(scene_dict(assets[shape], lighting, bsdf, assets["envmap"],
                                            resolution, spp))
            img = mi.render(scene, spp=spp, seed=seed)
            out[(shape, lighting)][name] = np.array(img, dtype=np.float32)[..., :3]
            if progress is not None:
                progress.update(1)
    return out
