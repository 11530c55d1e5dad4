"""Fixtures of the fault-matrix tests: models built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.onboard._daemon_support import models


@pytest.fixture(scope="session")
def model_paths(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("reliability-models"))
