"""nuscenes-devkit (with motmetrics for its tracking metrics) in its own cached venv, and running Python code in it with JSON in and out.

The devkit pins numpy < 2 and pulls in matplotlib, shapely, pycocotools..., so it never
enters the runtime's environment. It is installed once into

    $SPARSE4D_CACHE_DIR (default ~/.cache/sparse4d-edge)/nuscenes-devkit-1.2.0-<hash>-py<major><minor>

built in a temporary folder and moved into place with an atomic rename, so that an
interrupted install is never taken for a finished one (the first call installs it; later calls reuse it).

    python = devkit_python()                       # DevkitUnavailable (with the pip error) if it cannot be made
    out = run_in_devkit(SCRIPT, {"dataroot": ...})  # SCRIPT reads INPUT (a dict), sets OUTPUT (JSON-able)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from runtime.environment import CACHE_ENV, DEPRECATED_CACHE_ENV, cache_dir  # noqa: F401 - re-exported: the venv lives there
from runtime.errors import Sparse4DError
from runtime.jsonio import atomic_dir, read_json

DEVKIT_REQUIREMENT = "nuscenes-devkit==1.2.0"
# The devkit's tracking evaluation needs these too (not in its install requirements); 1.2.0's
# nuscenes/eval/tracking/mot.py is written for motmetrics 1.4.0.
DEVKIT_EXTRAS = ("motmetrics==1.4.0", "pandas<2.3")

# Wraps a script: INPUT from the JSON file argv[1], OUTPUT written to the JSON file argv[2].
_PRELUDE = "import json as _json, sys as _sys\nINPUT = _json.load(open(_sys.argv[1]))\nOUTPUT = None\n"
_EPILOGUE = "\nwith open(_sys.argv[2], 'w') as _f:\n    _json.dump(OUTPUT, _f)\n"


class DevkitUnavailable(Sparse4DError, RuntimeError):
    """The devkit venv cannot be made (no package index, no venv module...); the message has the pip error."""


class DevkitError(Sparse4DError, RuntimeError):
    """Code run inside the devkit venv failed; the message has the tail of its stderr."""


def _venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def venv_dir() -> Path:
    tag = hashlib.sha256(" ".join((DEVKIT_REQUIREMENT, *DEVKIT_EXTRAS)).encode()).hexdigest()[:8]
    name = f"{DEVKIT_REQUIREMENT.replace('==', '-')}-{tag}-py{sys.version_info.major}{sys.version_info.minor}"
    return cache_dir() / name


def devkit_python(progress=None) -> Path:
    """Path of the cached venv's python with nuscenes-devkit==1.2.0, making the venv on first use.

    progress: optional callable(str) told when a cold install starts. Raises DevkitUnavailable.
    """
    venv = venv_dir()
    if (venv / "READY").is_file():
        return _venv_python(venv)
    if progress is not None:
        progress(f"installing {DEVKIT_REQUIREMENT} into {venv} (once, about a minute)")
    t0 = time.perf_counter()
    with atomic_dir(venv, replace=False) as tmp:  # another process may finish first: its venv is used
        try:
            subprocess.run([sys.executable, "-m", "venv", str(tmp)], check=True, capture_output=True, timeout=120)
            pip = [
                str(_venv_python(tmp)),
                "-m",
                "pip",
                "install",
                "--progress-bar",
                "off",
                "--disable-pip-version-check",
            ]
            returncode, output = _stream(
                pip + ["--retries", "1", "--timeout", "20", DEVKIT_REQUIREMENT, *DEVKIT_EXTRAS],
                timeout=900,
                on_line=None if progress is None else (lambda line: _pip_progress(line, progress)),
            )
        except (subprocess.SubprocessError, OSError) as exc:
            raise DevkitUnavailable(f"cannot make a venv for {DEVKIT_REQUIREMENT}: {exc}") from None
        if returncode != 0:
            tail = output.strip()[-300:].replace("\n", " | ")
            raise DevkitUnavailable(f"cannot pip install {DEVKIT_REQUIREMENT} (no package index?): {tail}")
        (tmp / "READY").write_text("\n".join((DEVKIT_REQUIREMENT, *DEVKIT_EXTRAS)) + "\n")
    if progress is not None:
        progress(f"installed {DEVKIT_REQUIREMENT} in {time.perf_counter() - t0:.0f} s")
    return _venv_python(venv)


def _pip_progress(line: str, progress) -> None:
    """Pass pip's "Collecting X" and "Installing collected packages" lines on as progress."""
    line = line.strip()
    if line.startswith("Collecting "):
        progress("  " + line.split(" (", 1)[0])
    elif line.startswith("Installing collected packages"):
        progress("  installing the collected packages")


def _stream(cmd: list[str], timeout: float, on_line=None, log=None, **popen) -> tuple[int, str]:
    """Run cmd with stdout and stderr merged, giving each line to on_line and to the open file log
    as it comes -> (exit code, the whole output). Kills the process on timeout or interrupt."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)
    lines = []
    deadline = time.monotonic() + timeout
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if log is not None:
                log.write(line)
                log.flush()
            if on_line is not None:
                on_line(line.rstrip("\n"))
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(cmd, timeout)
        proc.wait(timeout=max(deadline - time.monotonic(), 1.0))
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc.returncode, "".join(lines)


def run_in_devkit(script: str, inputs: dict, timeout: float = 1800, echo=None, log=None, progress=None) -> Any:
    """Run `script` in the devkit venv; it reads the dict INPUT and sets OUTPUT (JSON-able), returned here.

    echo: optional callable(str) given each line the script prints (the devkit prints progress);
    log: optional path of a file that gets the whole output (replaced); progress: optional
    callable(str) told how a cold venv install goes (devkit_python). Without echo the output is
    shown only on failure. Raises DevkitUnavailable, DevkitError.
    """
    python = devkit_python(progress=progress if progress is not None else echo)
    with tempfile.TemporaryDirectory(prefix="sparse4d-devkit-") as tmp:
        src, inp, out = Path(tmp, "job.py"), Path(tmp, "input.json"), Path(tmp, "output.json")
        src.write_text(_PRELUDE + script + _EPILOGUE)
        inp.write_text(json.dumps(inputs))
        env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
        env.pop("PYTHONPATH", None)
        with contextlib.ExitStack() as stack:
            log_file = None if log is None else stack.enter_context(open(log, "w"))
            returncode, output = _stream(
                [str(python), str(src), str(inp), str(out)], timeout, on_line=echo, log=log_file, env=env, cwd=tmp
            )
        if returncode != 0 or not out.is_file():
            raise DevkitError(f"nuscenes-devkit job failed (exit {returncode}):\n{output[-3000:]}")
        return read_json(out, strict=False)
