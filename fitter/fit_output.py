"""The material folder a fit writes (docs/material-folder.md): the per-texel k_s, η and
albedo maps held to physics with their flags (:func:`texel_maps`), and the tables as they
are (:func:`dense_material`) or as a dictionary of canonical NDFs with a per-texel index
and rotation (:func:`dictionary_material`), the latter by default above
:data:`DENSE_LIMIT` texels (:func:`output_atoms`). :func:`fitter.pipeline.fit_capture`
writes it."""
from __future__ import annotations

import numpy as np

from microfacet.material import FIT_FLAGS, Material, observed_fraction

from .quality import bounded_parameters

#: Above this many texels ``fit`` writes the dictionary output unless told otherwise
#: (docs/material-folder.md): a dense material holds one 12 KB table per texel and, while
#: it is saved, its two masks as float32 images of the same size, about 3 GB at 256²
#: texels and 12 GB at 512², against 12 MB for 1024 canonical NDFs at any size.
DENSE_LIMIT = 256 * 256
#: Canonical NDFs of the default dictionary output (1 % relative error on the brushed
#: metal of docs/benchmarks.md, "The dictionary").
DEFAULT_ATOMS = 1024


def texel_maps(res, w, h, confidence=None, pooled=False) -> dict:
    """k_s, η, albedo (of a stage's result), held to physics with their flags
    (:func:`fitter.quality.bounded_parameters`), the fit's residual and synthesis
    ``confidence`` as the material's (H, W) maps. With η ``pooled`` per material, the
    texels whose own joint fit did not determine η are flagged ``eta_pooled``."""
    ks, albedo, eta, flags = bounded_parameters(res["ks"], res["albedo"], res["eta"], res["ok"], res["residual"])
    flags |= np.where(np.asarray(res["parametric"], bool), FIT_FLAGS["parametric"], 0)
    flags |= np.where(np.asarray(res["joint"], bool), FIT_FLAGS["joint_lobe"], 0)
    if pooled:
        flags |= np.where(np.asarray(res["eta_determined"], bool), 0, FIT_FLAGS["eta_pooled"])
    residual = np.nan_to_num(np.asarray(res["residual"], np.float64), nan=0.0, posinf=0.0)
    return dict(ks=ks.reshape(h, w, 3), eta=eta.reshape(h, w), albedo=albedo.reshape(h, w, 3),
                fit_residual=residual.reshape(h, w), fit_flags=flags.reshape(h, w),
                confidence=None if confidence is None else np.asarray(confidence, np.float32).reshape(h, w))


def dense_material(grid, res, maps, w, h, synthesized=None, provenance=None) -> Material:
    """One table per texel (index = texel number, rotation 0), with its masks and the
    per-texel ``maps`` of :func:`texel_maps`."""
    return Material(
        grid=grid, ndf=res["tables"], ndf_index=np.arange(w * h).reshape(h, w), rotation=0.0,
        **maps, observed=np.asarray(res["observed"], bool),
        synthesized=synthesized, provenance=provenance or {})


def dictionary_material(grid, res, maps, w, h, atoms, provenance=None, progress=True) -> Material:
    """``atoms`` canonical NDFs with a per-texel index and rotation (docs/method.md §6's
    compact output; :func:`fitter.dictionary.to_dictionary`). The per-bin masks do not
    survive the compression; each texel's coverage (fraction of bins observed) does,
    and the dictionary's relative error against the tables goes to the provenance."""
    from .dictionary import dictionary_error, to_dictionary

    canonical, index, rotation = to_dictionary(grid, res["tables"], n_atoms=atoms, progress=progress)
    err = dictionary_error(grid, res["tables"], canonical, index, rotation)
    return Material(
        grid=grid, ndf=canonical, ndf_index=index.reshape(h, w), rotation=rotation.reshape(h, w),
        **maps, coverage=observed_fraction(res["observed"]).reshape(h, w),
        provenance={**(provenance or {}), "dictionary": {"atoms": len(canonical), "relative_error": err}})


def output_atoms(texels: int, dictionary: int | None = None) -> int:
    """Canonical NDFs that :func:`fit_capture` writes for ``texels`` texels (0: dense, one
    table per texel).

    Parameters
    ----------
    texels : int
        Texels of the sample.
    dictionary : int, optional
        The caller's choice: K > 0 canonical NDFs, or 0 for the dense output. None: the
        dense output up to :data:`DENSE_LIMIT` texels, :data:`DEFAULT_ATOMS` canonical
        NDFs above.

    Returns
    -------
    int
    """
    if dictionary is not None:
        if dictionary < 0:
            raise ValueError(f"dictionary must be ≥ 0 (0: dense output), got {dictionary}")
        return int(dictionary)
    return DEFAULT_ATOMS if texels > DENSE_LIMIT else 0
