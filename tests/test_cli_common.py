"""What every command-line tool shares: `--version`, `runtime.__version__`, `--model default`, and one
line naming the extra to install when torch is missing (simulated in-process: sys.modules["torch"] = None
makes any `import torch` raise ModuleNotFoundError, as on a runtime-only install)."""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import json
import re
import sys
from pathlib import Path

import pytest

import runtime
from runtime import _version, default_model
from runtime.apps import missing_extra

REPO = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib", reason="Python 3.11+ reads pyproject.toml")
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
EXPORT_LINE = "needs the export extra (torch is not installed: pip install torch==2.13.0 '.[export]')"


def entry_point(target: str):
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def one_error_line(capsys, prog: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"{prog}: error: "), err
    return err


@pytest.fixture
def no_torch(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)


@pytest.fixture(scope="module")
def six_camera_dataset(tmp_path_factory) -> Path:
    """One synthetic scene of 2 keyframes at 90x160 (the default model's 6 cameras)."""
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("syn")
    write_dataset(root, scenes=1, frames_per_scene=2, seed=3, val_scenes=0, image_size=(90, 160), progress=False)
    return root


# --- versions -------------------------------------------------------------------------------


def test_runtime_version_is_the_distribution_version_from_pyproject():
    assert runtime.__version__ == PYPROJECT["project"]["version"]
    if _version.PYPROJECT.is_file():  # a checkout (an installed runtime has no pyproject.toml beside it)
        assert _version.pyproject_version() == PYPROJECT["project"]["version"]


def test_version_falls_back_to_pyproject_when_the_package_is_not_installed(monkeypatch, tmp_path):
    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    toml = tmp_path / "pyproject.toml"
    toml.write_text('[tool.x]\nversion = "9.9"\n\n[project]\nname = "p"\nversion = "1.2.3"\n[tool.y]\nversion = "7"\n')
    monkeypatch.setattr(_version, "PYPROJECT", toml)
    assert _version.package_version() == "1.2.3"
    assert _version.pyproject_version(toml) == "1.2.3"
    toml.write_text('[tool.x]\nversion = "9.9"\n')
    assert _version.pyproject_version(toml) == "unknown"
    assert _version.pyproject_version(tmp_path / "absent.toml") == "unknown"


@pytest.mark.parametrize("prog", sorted(SCRIPTS))
def test_every_console_script_prints_its_version(prog, capsys):
    main = entry_point(SCRIPTS[prog])
    try:
        rc = main(["--version"])
    except SystemExit as exc:
        rc = exc.code
    assert rc in (0, None)
    assert capsys.readouterr().out == f"{prog} {PYPROJECT['project']['version']}\n"


@pytest.mark.parametrize("prog", ["sparse4d-run", "sparse4d-eval", "sparse4d-synth", "sparse4d-train"])
def test_the_dataset_table_folder_is_table_version(prog, capsys):
    main = entry_point(SCRIPTS[prog])
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "--table-version" in text
    assert re.search(r"--version\s+show program's version number", text), text


def test_run_and_eval_read_the_table_folder_of_table_version(six_camera_dataset, tmp_path, capsys):
    from runtime.apps import eval as eval_app
    from runtime.apps import run as run_app

    base = ["--data", str(six_camera_dataset), "--table-version", "v1.0-nope"]
    assert run_app.main([*base, "--model", "default", "--out", str(tmp_path / "o")]) == 2
    assert "v1.0-nope: no such version folder" in one_error_line(capsys, "sparse4d-run")
    results = tmp_path / "r.json"
    results.write_text("{}")
    assert eval_app.main([*base, "--split", "val", "--results", str(results), "--out", str(tmp_path / "m")]) == 2
    assert "v1.0-nope: no such version folder" in one_error_line(capsys, "sparse4d-eval")


# --- --model default ------------------------------------------------------------------------


def test_sparse4d_run_takes_model_default(six_camera_dataset, tmp_path, capsys):
    from runtime.apps import run as run_app

    folder = runtime.default_model_dir()
    assert folder is not None, "this checkout ships runtime/models/default"
    out = tmp_path / "out"
    rc = run_app.main(["--data", str(six_camera_dataset), "--model", "default", "--out", str(out), "--no-bar"])
    assert rc == 0, capsys.readouterr().err
    recorded = json.loads((out / "run.json").read_text())["model_manifest_sha256"]
    assert recorded == hashlib.sha256((folder / "manifest.json").read_bytes()).hexdigest()
    assert (out / "results_nusc.json").is_file() and (out / "tracking_nusc.json").is_file()


def test_model_default_without_a_shipped_model_is_one_line(six_camera_dataset, monkeypatch, tmp_path, capsys):
    from benchmarks import fps
    from runtime.apps import demo
    from runtime.apps import run as run_app

    monkeypatch.setattr(default_model, "DEFAULT_MODEL_DIR", tmp_path / "absent")
    rc = run_app.main(["--data", str(six_camera_dataset), "--model", "default", "--out", str(tmp_path / "o")])
    assert rc == 2
    assert one_error_line(capsys, "sparse4d-run").endswith(
        "--model default: this install ships no default model (runtime/models/default)"
    )
    assert demo.main(["--model-dir", "default", "--out", str(tmp_path / "d")]) == 2
    assert "--model-dir default: this install ships no default model" in one_error_line(capsys, "sparse4d-demo")
    assert fps.main(["--model", "default", "--contenders", "ort-custom"]) == 2
    assert "--model default: this install ships no default model" in one_error_line(capsys, "sparse4d-fps")
    assert not (tmp_path / "o").exists() and not (tmp_path / "d").exists()


def test_demo_model_dir_default_runs_the_shipped_model(no_torch, tmp_path, capsys):
    from runtime.apps import demo

    out = tmp_path / "out"
    assert demo.main(["--model-dir", "default", "--frames", "1", "--threads", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model_dir"] == str(runtime.default_model_dir())
    assert (
        summary["input_size"] == json.loads((runtime.default_model_dir() / "manifest.json").read_text())["image_size"]
    )


# --- without torch: one line naming the extra ---------------------------------------------------


def test_fps_runs_the_ort_custom_contender_on_the_default_without_torch(no_torch, capsys):
    from benchmarks import fps

    rc = fps.main(
        ["--model", "default", "--contenders", "ort-custom", "--frames", "1", "--warmup", "1", "--threads", "1"]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "[warm-up] ort-custom: loaded" in out.out and "[warm-up] torch" not in out.out
    assert sys.modules["torch"] is None, "nothing replaced the blocked torch"


@pytest.mark.parametrize(
    "argv, what",
    [
        (["--model", "default", "--contenders", "torch,ort-custom"], "the torch contender"),
        (["--contenders", "ort-custom"], "exporting the benchmark's untrained models"),
    ],
)
def test_fps_without_torch_names_the_export_extra(no_torch, argv, what, capsys):
    from benchmarks import fps

    assert fps.main([*argv, "--frames", "1", "--warmup", "0"]) == 2
    err = one_error_line(capsys, "sparse4d-fps")
    assert f"{what} {EXPORT_LINE}" in err
    assert "--model DIR|default --contenders ort-custom runs" in err


def test_export_without_torch_names_the_export_extra(no_torch, tmp_path, capsys):
    from export.cli import main

    assert main(["--random-init", "--config", "micro", "--out", str(tmp_path / "o")]) == 2
    assert one_error_line(capsys, "sparse4d-export") == f"sparse4d-export: error: exporting {EXPORT_LINE}"
    assert not (tmp_path / "o").exists()


def test_train_without_torch_names_the_train_extra(no_torch, six_camera_dataset, tmp_path, capsys):
    from export.train.cli import main

    assert main(["--data", str(six_camera_dataset), "--out", str(tmp_path / "run")]) == 2
    assert one_error_line(capsys, "sparse4d-train") == (
        "sparse4d-train: error: training needs the train extra "
        "(torch is not installed: pip install torch==2.13.0 '.[train]')"
    )
    assert not (tmp_path / "run").exists()


def test_missing_extra_names_only_the_modules_of_the_extra():
    assert missing_extra(ModuleNotFoundError("x", name="torch.nn"), "export", "exporting") == f"exporting {EXPORT_LINE}"
    assert "scipy is not installed" in (missing_extra(ModuleNotFoundError(name="scipy"), "train", "training") or "")
    assert missing_extra(ModuleNotFoundError(name="scipy"), "export", "exporting") is None
    assert missing_extra(ModuleNotFoundError(name="runtime.nothing"), "export", "exporting") is None


def test_backend_flags_ask_for_one_mode_and_back():
    """--backend / --precision / --head-precision -> one runtime.backends.Mode, and backend_argv gives the flags
    of a Mode back (what benchmarks/precision.py hands to sparse4d-run)."""
    import argparse

    from runtime.apps import add_backend_arguments, backend_argv, backend_mode
    from runtime.backends import Mode

    p = argparse.ArgumentParser()
    add_backend_arguments(p)
    assert backend_mode(p.parse_args([])) == Mode("onnxruntime", None, None)
    args = p.parse_args(["--backend", "openvino", "--precision", "bf16", "--head-precision", "bf16"])
    assert backend_mode(args) == Mode("openvino", "bf16", "bf16")
    assert backend_argv(Mode("auto", None, None)) == ["--backend", "auto"]
    for mode in (Mode("auto", None, None), Mode("openvino", "int8", None), Mode("onnxruntime", "fp32", "fp32")):
        assert backend_mode(p.parse_args(backend_argv(mode))) == mode


def test_engine_takes_a_mode_in_place_of_its_three_keywords():
    from runtime.backends import MODES, Mode

    model = runtime.default_model_dir()
    if model is None:
        pytest.skip("this install ships no default model (runtime/models/default)")
    with pytest.raises(TypeError, match=r"^mode: expected a runtime.backends.Mode"):
        runtime.Engine(model, mode="ort-fp32")
    with pytest.raises(TypeError):  # the old keywords are gone: one way to ask
        runtime.Engine(model, precision="fp32")
    by_mode = runtime.Engine(model, threads=1, mode=Mode("onnxruntime", "fp32", None))
    assert by_mode.plan == runtime.Engine(model, threads=1, mode=MODES["ort-fp32"]).plan
    assert by_mode.precisions["encoder"] == "fp32" and set(by_mode.backends.values()) == {"onnxruntime"}


def test_the_entry_wrapper_turns_configuration_errors_into_one_line_and_exit_2(capsys):
    from runtime.apps import UsageError
    from runtime.apps.cli import error_exit, run_cli
    from runtime.errors import InputError

    def fails(exc):
        def body():
            raise exc

        return body

    assert run_cli("tool", lambda: 0) == 0 and run_cli("tool", lambda: 1) == 1
    assert capsys.readouterr().err == ""
    assert run_cli("tool", fails(UsageError("--x: expected 1, got 2\nsecond line"))) == 2
    assert capsys.readouterr().err == "tool: error: --x: expected 1, got 2\n"
    assert run_cli("tool", fails(InputError("cameras[0].fx", "expected > 0, got -1", "rig.json"))) == 2
    assert capsys.readouterr().err == "tool: error: rig.json: cameras[0].fx: expected > 0, got -1\n"
    with pytest.raises(KeyError):  # not a configuration error: a bug, with its traceback
        run_cli("tool", fails(KeyError("k")))
    assert run_cli("tool", fails(InputError(None, "k")), message=lambda e: f"{type(e).__name__}!") == 2
    assert capsys.readouterr().err == "tool: error: InputError!\n"
    torch_missing = ModuleNotFoundError("No module named 'torch'", name="torch")
    assert run_cli("tool", fails(torch_missing), extra=("export", "exporting")) == 2
    assert capsys.readouterr().err == f"tool: error: exporting {EXPORT_LINE}\n"
    with pytest.raises(ModuleNotFoundError):  # a module the extra does not bring
        run_cli("tool", fails(ModuleNotFoundError(name="runtime.nothing")), extra=("export", "exporting"))
    with pytest.raises(KeyboardInterrupt):
        run_cli("tool", fails(KeyboardInterrupt()))
    assert run_cli("tool", fails(KeyboardInterrupt()), interrupted="interrupted") == 130
    assert capsys.readouterr().err == "tool: interrupted\n"
    assert error_exit("tool", "verify failed", 1) == 1
    assert capsys.readouterr().err == "tool: error: verify failed\n"


def test_no_tool_prints_its_own_error_line():
    """runtime.apps.cli is the one home of the "PROG: error: ..." line (run_cli, error_exit)."""
    pattern = re.compile(r"""(print\(|SystemExit\()\s*f?["'][^"']*: error: """)
    offenders = [
        str(path.relative_to(REPO))
        for folder in ("runtime", "export", "benchmarks")
        for path in sorted((REPO / folder).rglob("*.py"))
        if path != REPO / "runtime" / "apps" / "cli.py" and pattern.search(path.read_text())
    ]
    assert offenders == ["benchmarks/viewers.py"]  # its SystemExit (exit code 1) is left as it was
