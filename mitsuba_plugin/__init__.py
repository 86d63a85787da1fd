"""Mitsuba 3 plugin: the ``tabulated_microfacet`` BSDF of docs/method.md §2-3.

Importing this package

1. points Dr.Jit at a libLLVM it accepts (``DRJIT_LIBLLVM_PATH``), unless already set;
2. selects a JIT variant unless one is already selected: ``llvm_ad_rgb`` by default,
   or the variant named by ``MICROFACET_VARIANT`` (for example ``cuda_ad_rgb``);
3. registers ``tabulated_microfacet``, ``ward`` (the analytic baseline of
   :mod:`fitter.baselines`) and ``reciprocal`` (the reciprocal part of a nested
   BSDF: :mod:`.reciprocal`) for that variant.

Call :func:`set_variant` to switch variants later; it re-registers the plugin.
"""
from __future__ import annotations

import importlib
import os
import sys

from . import llvm

llvm.configure()

import mitsuba as mi  # noqa: E402  (after the libLLVM is configured)

DEFAULT_VARIANT = "llvm_ad_rgb"
JIT_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb", "llvm_ad_spectral", "cuda_ad_spectral")


def set_variant(name: str | None = None) -> str:
    """Select a JIT variant and (re-)register the plugin for it.

    ``name`` None keeps a variant the user already selected, else takes
    ``MICROFACET_VARIANT`` or ``llvm_ad_rgb``. Scalar variants are refused: a Python
    BSDF there is over 100× slower.
    """
    if name is None:
        name = mi.variant() or os.environ.get("MICROFACET_VARIANT") or DEFAULT_VARIANT
    if not (name.startswith("llvm_") or name.startswith("cuda_")):
        raise ValueError(f"variant {name!r} is not a JIT variant; use one of {JIT_VARIANTS}")
    if name not in mi.variants():
        raise ValueError(f"Mitsuba has no variant {name!r} (available: {mi.variants()})")
    if name.startswith("llvm_") and llvm.find_libllvm() is None and \
            not os.environ.get("DRJIT_LIBLLVM_PATH"):
        raise RuntimeError(llvm._advice())
    mi.set_variant(name)
    # The BSDF classes derive from this variant's mi.BSDF: (re)define them now, the
    # shared base first, then tabulated_microfacet, the Ward baseline and ``reciprocal``.
    _reload("texel_bsdf")
    for module in ("bsdf", "ward", "reciprocal"):
        _reload(module).register()
    return name


def _reload(module: str):
    full = f"{__name__}.{module}"
    return importlib.reload(sys.modules[full]) if full in sys.modules else importlib.import_module(full)


variant = set_variant()
