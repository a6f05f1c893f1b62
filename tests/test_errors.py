"""One error family: every error a user can fix is a runtime.Sparse4DError, the tools catch that and
nothing wider (a bug keeps its traceback), and each member keeps the builtin type it had."""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime.apps import EXTRAS, UsageError
from runtime.apps.cli import run_cli
from runtime.errors import InputError, MissingExtra, MissingFile, Sparse4DError

REPO = Path(__file__).resolve().parents[1]
# Modules of optional extras: a project module that needs one that is absent is left out of the walk.
OPTIONAL = {m for _, modules in EXTRAS.values() for m in modules} | {
    "ray",
    "openvino",
    "mcap",
    "mcap_protobuf",
    "foxglove",
    "foxglove_sdk",
    "rerun",
    "websockets",
}
# The error classes of the project when this test was written (the walk must find at least these).
KNOWN = {
    "InputError",
    "MissingFile",
    "MissingExtra",
    "DatasetError",
    "BagError",
    "TfError",
    "PoseOutOfRange",
    "UsageError",
    "FramesError",
    "DemoError",
    "DevkitUnavailable",
    "DevkitError",
    "Untrusted",
    "TrainDataError",
    "TrainError",
    "CheckpointError",
    "CacheError",
    "ShipError",
}


def project_exception_classes() -> tuple[dict[str, type], list[str]]:
    """{module.Class: class} of every exception class defined in runtime/ and export/, and the modules
    left out because an optional extra is not installed."""
    found, skipped = {}, []
    for package in ("runtime", "export"):
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
            try:
                module = importlib.import_module(info.name)
            except ModuleNotFoundError as exc:
                if (exc.name or "").split(".")[0] not in OPTIONAL:
                    raise
                skipped.append(info.name)
                continue
            for name, obj in vars(module).items():
                if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == module.__name__:
                    found[f"{module.__name__}.{name}"] = obj
    return found, skipped


def test_every_error_class_of_runtime_and_export_is_a_sparse4d_error():
    pytest.importorskip("torch", reason="export/ needs the export extra (torch)")
    found, skipped = project_exception_classes()
    assert KNOWN <= {key.rsplit(".", 1)[1] for key in found}, (sorted(found), skipped)
    outside = sorted(key for key, cls in found.items() if not issubclass(cls, Sparse4DError))
    assert outside == [], f"error classes outside the runtime.errors family: {outside}"


def test_each_member_keeps_its_builtin_type_and_its_line():
    from runtime.bag import BagError
    from runtime.dataset import DatasetError
    from runtime.tf import PoseOutOfRange

    assert issubclass(InputError, ValueError) and issubclass(BagError, ValueError)
    assert issubclass(DatasetError, ValueError) and issubclass(PoseOutOfRange, ValueError)
    assert issubclass(MissingFile, FileNotFoundError) and issubclass(MissingExtra, ImportError)
    assert str(InputError("cameras[0].fx", "expected > 0, got -1", "rig.json")) == (
        "rig.json: cameras[0].fx: expected > 0, got -1"
    )
    assert str(MissingFile("rig.json: no such file")) == "rig.json: no such file"


def test_run_cli_reports_any_member_in_one_line_and_lets_a_bug_through(capsys):
    from runtime.bag import BagError
    from runtime.tf import TfError

    def fails(exc):
        def body():
            raise exc

        return body

    for exc in (BagError("a.mcap: no topic /cam"), TfError("no transform map -> base"), MissingFile("x: no such file")):
        assert run_cli("tool", fails(exc)) == 2
        assert capsys.readouterr().err == f"tool: error: {exc}\n"
    with pytest.raises(ZeroDivisionError):
        run_cli("tool", fails(ZeroDivisionError("a bug")))
    for builtin in (ValueError("v"), FileNotFoundError("f"), ImportError("i"), RuntimeError("r")):
        with pytest.raises(type(builtin)):  # outside the family: not a usage error any more
            run_cli("tool", fails(builtin))
    assert capsys.readouterr().err == ""


def _run_cli_calls() -> list[tuple[str, ast.Call]]:
    calls = []
    for folder in ("runtime", "export", "benchmarks"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if (
                    isinstance(node, ast.Call)
                    and getattr(node.func, "id", getattr(node.func, "attr", None)) == "run_cli"
                ):
                    calls.append((str(path.relative_to(REPO)), node))
    return calls


def test_no_tool_hands_run_cli_a_wider_set_of_errors():
    calls = _run_cli_calls()
    assert len(calls) >= 15, [p for p, _ in calls]  # every tool's main() (found by the walk)
    wide = [p for p, call in calls if len(call.args) > 2 or any(k.arg == "errors" for k in call.keywords)]
    assert wide == [], f"run_cli given its own errors (it catches runtime.Sparse4DError): {wide}"
    catch_all = [p for p, call in calls if "Exception" in ast.unparse(call)]
    assert catch_all == []


def test_a_bug_in_the_demo_keeps_its_traceback(monkeypatch, tmp_path):
    from runtime.apps import demo

    def bug(_args):
        raise ZeroDivisionError("a bug in the demo")

    monkeypatch.setattr(demo, "model_origin", bug)
    with pytest.raises(ZeroDivisionError, match="a bug in the demo"):
        demo.main(["--untrained", "--out", str(tmp_path / "out"), "--cache-dir", str(tmp_path / "cache")])


def test_a_bug_in_sparse4d_export_keeps_its_traceback(monkeypatch, tmp_path):
    pytest.importorskip("torch", reason="exporting needs the export extra (torch)")
    import export.model
    from export.cli import main

    def bug(_cfg):
        raise ZeroDivisionError("a bug in the export")

    monkeypatch.setattr(export.model, "build_model", bug)
    with pytest.raises(ZeroDivisionError, match="a bug in the export"):
        main(["--random-init", "--image-size", "64x192", "--out", str(tmp_path / "out")])


def test_a_bug_in_sparse4d_run_keeps_its_traceback_and_bad_input_is_one_line(monkeypatch, tmp_path, capsys):
    from runtime.apps import run

    argv = ["--data", str(tmp_path), "--model", str(tmp_path), "--out", str(tmp_path / "o")]
    assert run.main(argv) == 2  # no manifest.json: runtime.errors.MissingFile, one line
    err = capsys.readouterr().err
    assert err == f"sparse4d-run: error: --model: no manifest.json in {tmp_path} (run sparse4d-export first)\n"

    def bug(_args, _viewers=()):
        raise ZeroDivisionError("a bug in the run")

    monkeypatch.setattr(run, "_run", bug)
    with pytest.raises(ZeroDivisionError, match="a bug in the run"):
        run.main(argv)


def test_the_validators_raise_input_error_naming_the_field():
    from runtime.validate import check_lidar2img, check_size, check_timestamp

    with pytest.raises(InputError) as exc:
        check_size("input_size", (0, 704))
    assert (exc.value.field, exc.value.detail) == ("input_size", "expected two positive ints (H, W), got (0, 704)")
    with pytest.raises(InputError) as exc:
        check_timestamp(np.float32(1.5))
    assert exc.value.field == "timestamp" and str(exc.value).startswith("timestamp: expected seconds as a float")
    with pytest.raises(InputError) as exc:
        check_lidar2img(np.zeros((2, 4, 4)), 6)
    assert str(exc.value) == "lidar2img: expected shape (6, 4, 4) float64, got (2, 4, 4)"


def test_a_saved_bank_with_an_infinite_timestamp_names_the_field():
    from runtime.instance_bank import InstanceBank

    bank = InstanceBank()
    state = {k: np.asarray(v).copy() for k, v in bank.state_dict().items()}
    state.update(has_cache=np.array(True), timestamp=np.array(np.inf), lidar2global=np.eye(4))
    with pytest.raises(InputError) as exc:
        bank.load_state_dict(state)
    assert (exc.value.field, exc.value.detail) == ("timestamp", "expected a finite number of seconds, got inf")


def test_a_missing_file_is_both_a_file_not_found_error_and_a_sparse4d_error(tmp_path):
    from runtime.jsonio import read_json

    with pytest.raises(FileNotFoundError) as exc:
        read_json(tmp_path / "rig.json", max_bytes=1 << 20)
    assert isinstance(exc.value, Sparse4DError) and str(exc.value) == f"{tmp_path / 'rig.json'}: no such file"
    with pytest.raises(MissingFile):
        runtime.Rig.from_json(tmp_path / "rig.json")


def test_a_fleet_worker_reports_a_bug_with_its_traceback():
    from runtime.apps.fleet import bug_traceback

    try:
        1 / 0  # noqa: B018
    except ZeroDivisionError as exc:
        text = bug_traceback(exc)
    assert text is not None and text.startswith("Traceback (most recent call last):")
    assert text.endswith("ZeroDivisionError: division by zero") and "test_errors.py" in text
    assert bug_traceback(UsageError("--model: no manifest.json")) is None
