"""The model and the file formats shared by the rig, the fitter and the Mitsuba plugin.

- :mod:`microfacet.grid`: the NDF grid of docs/method.md §3 (lookup, rotation, integrals).
- :mod:`microfacet.ops`: the formulas of docs/method.md §2, for numpy and Dr.Jit alike.
- :mod:`microfacet.analytic`: analytic NDFs (GGX, Beckmann, Ward, satin, velvet).
- :mod:`microfacet.tables`: σ tables and sampling masses derived from NDF tables.
- :mod:`microfacet.brdf`: the full BRDF f of docs/method.md §2 evaluated for a material.
- :mod:`microfacet.material`: the material folder.
- :mod:`microfacet.capture`: the capture folder.
- :mod:`microfacet.procedural`: analytic ground-truth materials.
- :mod:`microfacet.ward_maps`: the Ward parameter folder (the ``ward`` BSDF's input).
- :mod:`microfacet.occlusion`: which texels the LED bar hides from a camera.
- :mod:`microfacet.reference`: the model evaluated in closed form at pixel rays.
- :mod:`microfacet.errors`, :mod:`microfacet.files`, :mod:`microfacet.exr`: the one error
  type of the formats, atomic files, EXR input and output.
"""
from .errors import FormatError
from .grid import DEFAULT_GRID, NDFGrid
from .material import Material

__all__ = ["DEFAULT_GRID", "FormatError", "Material", "NDFGrid"]
