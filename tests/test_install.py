"""`pip install .` leaves the checkout as it was: a read-only copy of the checkout builds its wheel (the
C++ op library included, scikit-build-core's build in a temporary folder) and nothing under it changes."""

from __future__ import annotations

import importlib.util
import os
import shutil
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def checkout_files() -> list[str]:
    """The checkout's files as git sees them (tracked, and untracked ones it does not ignore)."""
    if shutil.which("git") is None:
        pytest.skip("needs git to list the checkout's files")
    done = subprocess.run(
        ["git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        capture_output=True,
    )
    if done.returncode != 0:
        pytest.skip(f"not a git checkout: {done.stderr.decode(errors='replace').strip()}")
    return sorted({name for name in done.stdout.decode().split("\0") if name and (REPO / name).is_file()})


def tree_state(root: Path) -> dict[str, tuple]:
    """Every path under root -> (kind, size, modification time): what a write anywhere would change."""
    state = {}
    for path in [root, *root.rglob("*")]:
        st = path.lstat()
        state[str(path.relative_to(root))] = (stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns)
    return state


def set_writable(root: Path, writable: bool) -> None:
    for path in [root, *root.rglob("*")]:
        mode = path.lstat().st_mode
        bits = stat.S_IWUSR if writable else (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
        os.chmod(path, mode | bits if writable else mode & ~bits)


@pytest.mark.slow
def test_pip_wheel_of_a_read_only_checkout_writes_nothing_into_it(tmp_path):
    src, wheels = tmp_path / "checkout", tmp_path / "wheels"
    for name in checkout_files():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, src / name)
    set_writable(src, False)
    before = tree_state(src)
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels), str(src)]
    if importlib.util.find_spec("scikit_build_core") is not None:
        command.insert(4, "--no-build-isolation")  # else pip fetches the build backend from its index
    try:
        done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True)
        after = tree_state(src)
    finally:
        set_writable(src, True)  # so that tmp_path can be removed
    assert done.returncode == 0, f"pip wheel of a read-only checkout failed:\n{(done.stdout + done.stderr)[-3000:]}"
    written = sorted(set(after) ^ set(before) | {p for p in before if p in after and before[p] != after[p]})
    assert written == [], f"pip wheel wrote into the checkout: {written[:20]}"
    (wheel,) = wheels.glob("sparse4d_edge-*.whl")
    assert "runtime/lib/libsparse4d_ops.so" in zipfile.ZipFile(wheel).namelist()
