"""``fit-material render SCENE.xml -o IMAGE``: render a Mitsuba scene that uses
``tabulated_microfacet`` (or the ``ward`` baseline BSDF), writing EXR and PNG."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from microfacet.errors import FormatError
from microfacet.exr import write_exr
from microfacet.files import write_atomic


def _defines(ctx, param, values):
    out = {}
    for v in values:
        if "=" not in v:
            raise click.BadParameter(f"expected NAME=VALUE, got {v!r}")
        k, val = v.split("=", 1)
        # a path that exists from here is made absolute: Mitsuba would resolve it
        # relative to the scene file
        out[k.strip()] = str(Path(val).resolve()) if val and Path(val).exists() else val
    return out


def to_srgb8(img: np.ndarray) -> np.ndarray:
    """Linear RGB → 8-bit sRGB (clipped), for the PNG preview."""
    x = np.clip(np.nan_to_num(img), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def write_png(path, img: np.ndarray) -> Path:
    """An sRGB PNG of a linear image (matplotlib's writer, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    path = Path(path)
    return write_atomic(path, lambda f: mpimg.imsave(f, to_srgb8(img), format="png"))


def render_scene(scene_file, spp: int | None = None, variant: str | None = None,
                 defines: dict | None = None, seed: int = 0) -> np.ndarray:
    """Load and render ``scene_file``; returns linear RGB (H, W, 3) float32."""
    import mitsuba_plugin

    if variant:
        mitsuba_plugin.set_variant(variant)
    import mitsuba as mi

    scene_file = Path(scene_file)
    if not scene_file.is_file():
        raise FormatError(scene_file, "scene file does not exist")
    try:
        scene = mi.load_file(str(scene_file), **(defines or {}))
    except Exception as e:   # Mitsuba's parser raises RuntimeError with file/line details
        raise FormatError(scene_file, f"Mitsuba could not load the scene: {e}") from e
    img = mi.render(scene, spp=spp or 0, seed=seed)
    return np.array(img, dtype=np.float32)[..., :3]


@click.command()
@click.argument("scene", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="output image; IMAGE.exr (linear) and IMAGE.png (sRGB) are written")
@click.option("--spp", type=click.IntRange(min=1), default=None,
              help="samples per pixel (default: the scene's sampler)")
@click.option("--variant", default=None,
              help="Mitsuba JIT variant, e.g. llvm_ad_rgb (default) or cuda_ad_rgb")
@click.option("-D", "--define", "defines", multiple=True, callback=_defines, metavar="NAME=VALUE",
              help="set a <default> parameter of the scene (repeatable)")
@click.option("--seed", type=int, default=0, show_default=True)
def render(scene, output, spp, variant, defines, seed):
    """Render SCENE.xml (which may use the tabulated_microfacet BSDF) to OUTPUT."""
    out = Path(output)
    if out.suffix.lower() in (".exr", ".png"):
        out = out.with_suffix("")
    try:
        img = render_scene(scene, spp, variant, defines, seed)
    except ValueError as e:
        if isinstance(e, FormatError):
            raise
        raise click.UsageError(str(e))
    out.parent.mkdir(parents=True, exist_ok=True)
    exr, png = out.with_name(out.name + ".exr"), out.with_name(out.name + ".png")
    write_exr(exr, {"RGB": img})
    write_png(png, img)
    click.echo(f"wrote {exr} and {png} ({img.shape[1]}x{img.shape[0]})")
