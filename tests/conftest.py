"""Shared fixtures: the plugin is imported once (it configures libLLVM and the variant)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import mitsuba_plugin  # noqa: F401  (libLLVM, variant, plugin registration)

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data(*parts) -> Path:
    """A file in ../shared/data, or skip the test when the folder is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs {path} (the project's shared measured data), which is absent")
    return path


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
