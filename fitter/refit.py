"""The refit after synthesis (docs/method.md §5 step 5, docs/fitting.md "The stages"):
the partial fit again, with σ and the unobserved bins from the completed tables."""
from __future__ import annotations

from microfacet.grid import DEFAULT_GRID, NDFGrid

from .partial import PartialNDFFit
from .samples import TexelSamples


def refit(samples: TexelSamples, completed_tables, grid: NDFGrid = DEFAULT_GRID,
          **kwargs) -> PartialNDFFit:
    """Method.md §5 step 5 after synthesis: σ from the completed tables (then from the
    updated ones); the observed bins, k_s and a_d re-fitted (η too unless ``eta`` holds
    it, as :func:`fitter.pipeline.fit_capture` does); the unobserved bins from the
    completed tables, scaled to the observed ones.

    Parameters
    ----------
    samples : TexelSamples
        BRDF samples of N texels.
    completed_tables : (N, nt, nphi) array
        The NDFs completed by synthesis (docs/method.md §6), on ``grid``.
    **kwargs
        Further :class:`PartialNDFFit` parameters (``max_iter``, ``tol``, ``eta``, ...).
    """
    return PartialNDFFit(grid, **kwargs).fit(samples, base_tables=completed_tables)
