"""Shared fixtures and the two markers of the suite.

Markers (registered in pyproject.toml):

    slow      exports a model or runs the network at full size. Every test whose fixtures include
              one of SLOW_FIXTURES is marked automatically; a test that exports by other means
              carries @pytest.mark.slow itself (the `exported_model` factory refuses otherwise).
    network   needs the cached nuScenes-devkit venv (pip downloads it on first use).

The fast loop is `python -m pytest -q -m "not slow and not network"`; the full suite is
`python -m pytest -q`.

Exports are cached for one test session: `exported_model(*cli_args)` runs `sparse4d-export`
once per distinct argument list and hands every later caller the same directory.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

# Fixtures that export a model (or run something that does): a test using any of them is slow.
SLOW_FIXTURES = {"small_model_dir", "exported_model", "model_cache"}

# Fixtures that need the nuScenes-devkit venv (pip installs it on first use): a test using one is `network`.
NETWORK_FIXTURES = {"devkit_python"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if SLOW_FIXTURES & names:
            item.add_marker(pytest.mark.slow)
        if NETWORK_FIXTURES & names:
            item.add_marker(pytest.mark.network)


@pytest.fixture(scope="session", autouse=True)
def tuning_cache(tmp_path_factory):
    """Backend "auto" tunes into this session's own folder (and the tools the tests start inherit it),
    never into the user's cache (runtime.tune)."""
    path = tmp_path_factory.mktemp("tuning_cache")
    old = os.environ.get("SPARSE4D_TUNE_CACHE")
    os.environ["SPARSE4D_TUNE_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("SPARSE4D_TUNE_CACHE", None)
    else:
        os.environ["SPARSE4D_TUNE_CACHE"] = old


class ExportCache:
    """One `sparse4d-export` run per distinct argument list, kept under `root` for the test session."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.dirs: dict[tuple[str, ...], Path] = {}

    def get(self, *args) -> Path:
        """The model directory exported with these CLI arguments (without --out)."""
        key = tuple(str(a) for a in args)
        if key not in self.dirs:
            pytest.importorskip("torch", reason="exporting needs the export extra (torch)")
            from export.cli import main

            out = self.root / ("model-" + hashlib.sha256("\0".join(key).encode()).hexdigest()[:12])
            rc = main([*key, "--out", str(out)])
            assert rc == 0, f"sparse4d-export {' '.join(key)} failed (exit {rc})"
            self.dirs[key] = out
        return self.dirs[key]

    __call__ = get


@pytest.fixture(scope="session")
def export_root(tmp_path_factory) -> Path:
    """The session's scratch directory for exported models and the checkpoints they come from."""
    return tmp_path_factory.mktemp("exports")


@pytest.fixture(scope="session")
def export_cache(export_root) -> ExportCache:
    return ExportCache(export_root)


@pytest.fixture
def exported_model(export_cache, request) -> ExportCache:
    """exported_model(*cli_args) -> model dir; one export per argument list per test session.

    Only for tests marked slow (the marker is added automatically when a test requests this
    fixture; a test that reaches it through request.getfixturevalue must carry the mark).
    """
    if request.node.get_closest_marker("slow") is None:
        raise pytest.UsageError(f"{request.node.nodeid} exports a model: mark it @pytest.mark.slow")
    return export_cache


@pytest.fixture(scope="session")
def model_cache(tmp_path_factory) -> Path:
    """The export.cache root of this test session: sparse4d-demo and sparse4d-fps runs in the
    tests pass it as --cache-dir, so they reuse `small_model_dir` instead of exporting again.

    $SPARSE4D_TEST_MODEL_CACHE=DIR keeps it between runs (the cache re-exports whatever no longer
    matches the export code)."""
    keep = os.environ.get(MODEL_CACHE_ENV)
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        return Path(keep)
    return tmp_path_factory.mktemp("model_cache")


MODEL_CACHE_ENV = "SPARSE4D_TEST_MODEL_CACHE"
SMALL_MODEL_LOG: list[str] = []  # the progress lines of the export that made small_model_dir
SMALL_MODEL_SPEC: list = []  # [the export.cache.ModelSpec of small_model_dir]


@pytest.fixture(scope="session")
def small_model_dir(model_cache) -> Path:
    """A 6-camera 64x192 model with deterministic untrained weights (seed 0, custom op), in the
    session's export cache: model_cache / <its export.cache key>."""
    pytest.importorskip("torch", reason="exporting needs the export extra (torch)")
    from export.cache import ModelSpec, ensure_model
    from export.config import Sparse4DConfig

    spec = ModelSpec.untrained(Sparse4DConfig(image_size=(64, 192)), seed=0)
    SMALL_MODEL_SPEC[:] = [spec]
    model_dir, _ = ensure_model(spec, model_cache / spec.key, exported_by="tests", progress=SMALL_MODEL_LOG.append)
    return model_dir
