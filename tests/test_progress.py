"""runtime.progress and runtime.environment.peak_rss_mb: the tools' one bar fallback and one memory probe."""

from __future__ import annotations

import sys

import pytest

from runtime.environment import peak_rss_mb
from runtime.progress import progress_bar


def test_no_bar_when_not_wanted_or_without_tqdm(monkeypatch):
    assert progress_bar(10, "x", wanted=False) is None
    monkeypatch.setitem(sys.modules, "tqdm", None)  # `from tqdm import tqdm` now fails
    assert progress_bar(10, "x") is None


def test_a_tqdm_bar_on_stderr_with_the_options_given(capsys):
    pytest.importorskip("tqdm")
    bar = progress_bar(7, "scene 0/2", unit="it", initial=2, dynamic_ncols=True)
    assert (bar.total, bar.n, bar.unit, bar.desc) == (7, 2, "it", "scene 0/2")
    bar.update(1)
    bar.close()
    err = capsys.readouterr().err
    assert "scene 0/2" in err and "3/7" in err


def test_peak_rss_is_at_least_what_this_process_holds_now():
    resource = pytest.importorskip("resource")
    assert resource is not None
    before = peak_rss_mb()
    block = bytearray(64 << 20)  # 64 MiB, touched
    block[::4096] = b"\1" * len(block[::4096])
    after = peak_rss_mb()
    assert before is not None and after is not None and after >= before > 1.0
    assert after >= 64.0
    del block
