"""Shared fixtures: models are compiled once per module where tests only read them."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
# The suite sees the shipped six only: a developer's own parts folder would change every class list. Tests of
# user parts point TWIN_PARTS_DIR at their own folder (monkeypatch.setenv).
os.environ["TWIN_PARTS_DIR"] = tempfile.mkdtemp(prefix="twin-test-parts-")
# The detector's ONNX exports (twin.detect.export.cached_onnx) go to a folder of the run's own, not the user's.
os.environ["TWIN_CACHE_DIR"] = tempfile.mkdtemp(prefix="twin-test-cache-")

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
