"""The runtime's layering contract (pyproject.toml, `lint-imports`) fails on a deliberate violation of each layer.

Each case writes one upward import into a temporary copy of the runtime package's sources and runs import-linter
on the copy with the runtime's layers contract of pyproject.toml; the check must fail naming that contract and
the import. An unchanged copy must pass, so the failures come from the violations.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter", reason="import-linter is not installed (pip install import-linter)")
tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python 3.11's tomllib")

REPO = Path(__file__).resolve().parents[1]
LAYERS_PREFIX = "runtime's layers"

# (module that gets the import, module it imports, the boundary it crosses)
VIOLATIONS = [
    ("validate", "decode", "base imports model"),
    ("decode", "session", "model imports engine and session"),
    ("session", "nuscenes_io", "engine and session import I/O"),
    ("session", "engine", "session imports engine (independent siblings)"),
    ("bag", "sim.world", "I/O imports sim"),
    ("rig", "viz.frame", "model imports an optional part"),
]


def _layers_contract() -> dict:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    found = [c for c in config["contracts"] if c["name"].startswith(LAYERS_PREFIX)]
    assert len(found) == 1, f"expected one contract named {LAYERS_PREFIX!r}..., got {[c['name'] for c in found]}"
    return found[0]


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(value)  # strings and lists of strings: JSON's form is TOML's


@pytest.fixture
def tree(tmp_path):
    """A copy of runtime/'s .py files and a config holding only the layers contract -> (tmp root, contract name)."""
    for src in (REPO / "runtime").rglob("*.py"):
        if "__pycache__" in src.parts:
            continue
        dst = tmp_path / src.relative_to(REPO)
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(src.read_bytes())
    contract = _layers_contract()
    lines = ["[tool.importlinter]", 'root_packages = ["runtime"]', "", "[[tool.importlinter.contracts]]"]
    lines += [f"{key} = {_toml_value(value)}" for key, value in contract.items()]
    (tmp_path / "pyproject.toml").write_text("\n".join(lines) + "\n")
    return tmp_path, contract["name"]


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root), "COLUMNS": "2000", "NO_COLOR": "1"}
    code = "from importlinter.cli import lint_imports_command; lint_imports_command()"
    return subprocess.run(
        [sys.executable, "-c", code, "--no-cache", "--no-logo", "pyproject.toml"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
    )


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_the_unchanged_copy_keeps_the_contract(tree):
    root, name = tree
    run = _lint(root)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"{name} KEPT" in _flat(run.stdout)


@pytest.mark.parametrize(("importer", "imported", "boundary"), VIOLATIONS, ids=[v[2] for v in VIOLATIONS])
def test_a_deliberate_violation_breaks_the_contract(tree, importer, imported, boundary):
    root, name = tree
    path = root / "runtime" / f"{importer}.py"
    path.write_text(path.read_text() + f"\nimport runtime.{imported}  # deliberate violation: {boundary}\n")
    run = _lint(root)
    out = _flat(run.stdout)
    assert run.returncode == 1, run.stdout + run.stderr
    assert f"{name} BROKEN" in out, run.stdout
    assert f"runtime.{importer} -> runtime.{imported}" in out, run.stdout


def test_every_module_of_the_core_is_in_the_mypy_strict_list():
    """The core's four layers (the last four of the contract) are exactly the modules that pyproject's
    [tool.mypy.overrides] checks with mypy --strict's flags, so a new core module cannot skip them."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]
    layers = _layers_contract()["layers"]
    core = {f"runtime.{name.strip('() ')}" for layer in layers[-4:] for name in layer.replace("|", ":").split(":")}
    strict = [o for o in config["mypy"]["overrides"] if o.get("disallow_untyped_defs")]
    assert len(strict) == 1, strict
    listed = set(strict[0]["module"]) - {"runtime"}
    # a package of the core lists its submodules too (runtime.backends.openvino)
    listed_tops = {m for m in listed if m.count(".") == 1}
    assert listed_tops == core, f"missing {sorted(core - listed_tops)}, not in the core {sorted(listed_tops - core)}"
    flags = ("disallow_incomplete_defs", "disallow_any_generics", "warn_return_any", "disallow_untyped_calls")
    assert all(strict[0].get(f) is True for f in flags), {f: strict[0].get(f) for f in flags}
