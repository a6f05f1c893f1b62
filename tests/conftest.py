"""Shared fixtures: one tmp directory for every exported model of the test session."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def export_root(tmp_path_factory):
    return tmp_path_factory.mktemp("exports")


@pytest.fixture(scope="session")
def small_model_dir(export_root):
    """A 6-camera 64x192 model with deterministic untrained weights, exported by the CLI (custom op)."""
    pytest.importorskip("torch", reason="exporting needs the export extra (torch)")
    from export.cli import main

    out = export_root / "small_random"
    assert main(["--random-init", "--seed", "0", "--image-size", "64x192", "--out", str(out), "--no-verify"]) == 0
    return out
