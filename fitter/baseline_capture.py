"""The baselines of a whole capture (docs/method.md §7): their registry by name, the fit
of every texel chunk by chunk, and a fitted Ward baseline as the parameter folder the
``ward`` BSDF renders. The models themselves are in :mod:`fitter.baselines` and :mod:`fitter.ggx_baseline`."""
from __future__ import annotations

import numpy as np

from microfacet.ward_maps import WardMaps

from .baselines import ALPHA_MIN, AnalyticBaseline, AnisotropicWard, IsotropicWard
from .ggx_baseline import AnisotropicGGX


def ward_maps(model: AnalyticBaseline, height: int, width: int) -> WardMaps:
    """A fitted Ward baseline as the Ward parameter folder that the ``ward`` BSDF renders."""
    m = model.maps(height, width)
    return WardMaps(m["albedo"], m["ks"], np.maximum(m["alpha_u"], ALPHA_MIN),
                    np.maximum(m["alpha_v"], ALPHA_MIN), m["angle"])


BASELINES = {cls.name: cls for cls in (IsotropicWard, AnisotropicWard, AnisotropicGGX)}


def fit_baselines(samples, names=tuple(BASELINES), **kw) -> dict[str, AnalyticBaseline]:
    """Fit each named baseline to ``samples``."""
    return {n: BASELINES[n](**kw).fit(samples) for n in names}


def fit_baselines_to_capture(capture, names=tuple(BASELINES), chunk: int = 4096,
                             progress: bool = False, **kw) -> dict[str, AnalyticBaseline]:
    """Fit each named baseline to every texel of a capture folder, reading the samples
    chunk by chunk (:func:`fitter.samples.extract_samples`) so memory stays bounded."""
    from microfacet.capture import Manifest

    from .samples import extract_samples

    manifest = Manifest.load(capture)
    n = manifest.sample.texels[0] * manifest.sample.texels[1]
    starts = range(0, n, chunk)
    if progress:
        from tqdm import tqdm
        starts = tqdm(starts, desc="fitting baselines", unit="chunk", leave=False)
    parts: dict[str, list] = {k: [] for k in names}
    for a in starts:
        s = extract_samples(capture, manifest, texels=slice(a, min(a + chunk, n)))
        for k in names:
            parts[k].append(BASELINES[k](**kw).fit(s))
    return {k: BASELINES[k].merge(v) for k, v in parts.items()}
