"""Every texel's BRDF samples, read once from the capture into the work folder
(docs/fitting.md, "Resuming: the work folder", the sample cache).

:func:`fitter.samples.extract_samples` reads every image whole for the texels it is
asked for, so a fit in chunks decodes each image once per chunk and stage: at the
paper's 800² texels, 157 chunks of 4096 texels × 400 images × 42 ms per 8.6 MB EXR is
44 minutes of decoding per stage. :func:`write_sample_cache` reads each image once, for
every texel, and writes ρ and the valid mask as ``.npy`` files, sample-major ((Q, N, 3)
float32 and (Q, N) bool: one image's texels are contiguous when written, one chunk's
texels are Q contiguous runs when read), with the exclusion report of the whole capture;
:func:`cached_samples` gives a chunk's :class:`~fitter.samples.TexelSamples` from them,
its geometry recomputed. The samples are those of ``extract_samples`` (the same
per-image steps, :func:`fitter.samples.image_radiance`), ρ rounded to float32.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from microfacet.capture import Manifest
from microfacet.files import new_memmap
from microfacet.occlusion import occluded
from microfacet.radiometry import brdf_from_radiance, light_directions

from .samples import (TexelSamples, bilinear_taps, camera_manifest, check_usable, image_radiance,
                      join_samples, merge_exclusions, new_exclusions, texel_geometry, texel_indices)

#: Written last: a folder with it holds a complete cache.
REPORT = "exclusions.json"


def _cameras(manifest: Manifest):
    """(first sample index, single-camera manifest) of each camera, in the sample order
    of :func:`fitter.samples.join_samples`."""
    q0 = 0
    for k in range(manifest.n_cameras):
        m = camera_manifest(manifest, k)
        yield q0, m
        q0 += len(m.images)


def write_sample_cache(capture, manifest: Manifest, folder, strict: bool = False,
                       min_image_fraction: float = 0.5, progress: bool = False) -> dict:
    """Read every image of ``capture`` once and write every texel's samples to ``folder``.

    Parameters
    ----------
    capture : path
        The capture folder.
    manifest : Manifest
        Its manifest.
    folder : path
        Where the cache goes (in the fit's work folder); a complete cache there is reused.
    strict, min_image_fraction, progress
        As :func:`fitter.samples.extract_samples`.

    Returns
    -------
    dict
        The exclusion report of the whole capture (:mod:`fitter.samples`).
    """
    folder = Path(folder)
    if (folder / REPORT).is_file():
        return json.loads((folder / REPORT).read_text())
    folder.mkdir(parents=True, exist_ok=True)
    rows, cols = texel_indices(manifest)
    shape = (len(manifest.images), rows.size)
    rho = new_memmap(folder / "rho.tmp.npy", np.float32, shape + (3,))
    valid = new_memmap(folder / "valid.tmp.npy", bool, shape)
    report = {}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=shape[0], desc="reading images once", unit="img", leave=False)
    for q0, m in _cameras(manifest):
        x = m.sample.texel_positions()[rows, cols]
        taps = bilinear_taps(m.camera, m.camera.project(x))
        inside = taps[3]
        blocked = occluded(m, x) & inside
        ex = new_exclusions(m, inside, blocked)
        for j, im in enumerate(m.images):
            read = image_radiance(capture, im, m.camera, taps, ex)
            ok = np.zeros(rows.size, bool)
            r = np.zeros((rows.size, 3))
            if read is not None:
                wi, dist2 = light_directions(im.light_position[None], x)
                r = brdf_from_radiance(read[0][None], np.asarray(im.intensity)[None], wi, dist2)[0]
                ok = inside & ~blocked[j] & read[1] & np.all(np.isfinite(r), axis=-1)
            rho[q0 + j] = np.where(ok[:, None], r, 0.0)
            valid[q0 + j] = ok
            if bar is not None:
                bar.update()
        check_usable(capture, m, ex, strict, min_image_fraction)
        report = merge_exclusions(report, ex) if report else ex
    if bar is not None:
        bar.close()
    for a, name in ((rho, "rho"), (valid, "valid")):
        a.flush()
        os.replace(folder / f"{name}.tmp.npy", folder / f"{name}.npy")
    tmp = folder / f"{REPORT}.tmp"
    tmp.write_text(json.dumps(report))
    os.replace(tmp, folder / REPORT)
    return report


def cached_samples(folder, manifest: Manifest, texels: slice) -> TexelSamples:
    """The samples of the texels ``texels`` (a slice of flat row-major indices) from the
    cache in ``folder`` (:func:`write_sample_cache`), as ``extract_samples`` gives them (ρ in
    float32), with an empty exclusion report: the cache's is the whole capture's."""
    folder = Path(folder)
    rows, cols = texel_indices(manifest, texels)
    rho, valid = (np.load(folder / f"{k}.npy", mmap_mode="r") for k in ("rho", "valid"))
    parts = []
    for q0, m in _cameras(manifest):
        _, wi, _, wo = texel_geometry(m, rows, cols)
        q = slice(q0, q0 + len(m.images))
        parts.append(TexelSamples(rows, cols, wi, wo, np.array(rho[q, texels], np.float64),
                                  np.array(valid[q, texels]), {}))
    return join_samples(parts)
