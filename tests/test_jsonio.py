"""runtime.jsonio: one strict reader, one written form, folders written whole."""

from __future__ import annotations

import json
import os

import pytest

from runtime.errors import InputError, MissingFile
from runtime.jsonio import atomic_dir, json_text, read_json, write_json


def test_the_written_form_is_indent_2_with_a_trailing_newline(tmp_path):
    doc = {"b": [1, 2.5], "a": {"x": None}}
    write_json(tmp_path / "d.json", doc)
    assert (tmp_path / "d.json").read_text() == '{\n  "b": [\n    1,\n    2.5\n  ],\n  "a": {\n    "x": null\n  }\n}\n'
    assert json_text(doc, sort_keys=True).startswith('{\n  "a"')
    assert json_text(doc, indent=None) == '{"b": [1, 2.5], "a": {"x": null}}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json"]  # no temporary left


def test_nan_is_refused_naming_the_field_and_nothing_is_written(tmp_path):
    with pytest.raises(InputError) as exc:
        write_json(tmp_path / "b.json", {"runs": [{"loss": 1.0}, {"loss": float("nan")}]})
    assert str(exc.value) == f"{tmp_path / 'b.json'}: runs[1].loss: expected a finite number, got NaN or Infinity"
    assert isinstance(exc.value, ValueError) and list(tmp_path.iterdir()) == []
    write_json(tmp_path / "m.json", {"x": float("nan")}, allow_nan=True, atomic=False)
    assert (tmp_path / "m.json").read_text() == '{\n  "x": NaN\n}\n'


def test_an_atomic_write_that_fails_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.json"
    write_json(target, {"v": 1})
    with pytest.raises(TypeError):
        write_json(target, {"v": object()})
    assert json.loads(target.read_text()) == {"v": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_strict_read_refuses_nan_duplicates_and_big_files(tmp_path):
    path = tmp_path / "r.json"
    path.write_text('{"a": NaN}')
    with pytest.raises(InputError, match=r"r\.json: expected finite numbers, got NaN$"):
        read_json(path)
    assert read_json(path, strict=False)["a"] != read_json(path, strict=False)["a"]  # NaN, as json reads it
    path.write_text('{"a": 1, "a": 2}')
    with pytest.raises(InputError, match="expected unique keys, got 'a' twice"):
        read_json(path)
    assert read_json(path, strict=False) == {"a": 2}
    with pytest.raises(InputError, match=r"expected at most 4 bytes, got 16$"):
        read_json(path, max_bytes=4)
    path.write_text("{not json")
    with pytest.raises(InputError, match=r"r\.json: expected a JSON info file, got invalid JSON \(Expecting"):
        read_json(path, "a JSON info file", strict=False)
    path.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match="expected UTF-8 JSON, got UnicodeDecodeError"):
        read_json(path)
    with pytest.raises(MissingFile, match="absent.json: no such file"):
        read_json(tmp_path / "absent.json")
    with pytest.raises(InputError, match="expected a regular file"):
        read_json(tmp_path)


def test_atomic_dir_replaces_a_folder_whole(tmp_path):
    out = tmp_path / "report"
    with atomic_dir(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".report.tmp") and not out.exists()
        (tmp / "index.html").write_text("one")
    assert (out / "index.html").read_text() == "one" and oct(out.stat().st_mode & 0o777) == oct(0o755)
    with atomic_dir(out) as tmp:
        (tmp / "index.html").write_text("two")
        assert (out / "index.html").read_text() == "one"  # the old folder until the block ends
    assert [p.name for p in out.iterdir()] == ["index.html"] and (out / "index.html").read_text() == "two"
    assert [p.name for p in tmp_path.iterdir()] == ["report"]


def test_atomic_dir_that_fails_keeps_the_old_folder(tmp_path):
    out = tmp_path / "model"
    out.mkdir()
    (out / "a").write_text("old")
    with pytest.raises(RuntimeError, match="writer died"):
        with atomic_dir(out) as tmp:
            (tmp / "a").write_text("half")
            raise RuntimeError("writer died")
    assert (out / "a").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["model"]


def test_atomic_dir_without_replace_keeps_the_first_writers_folder(tmp_path):
    out = tmp_path / "venv"
    with atomic_dir(out, replace=False) as tmp:
        (tmp / "READY").write_text("mine")
        out.mkdir()  # another process finished first
        (out / "READY").write_text("theirs")
    assert (out / "READY").read_text() == "theirs" and [p.name for p in tmp_path.iterdir()] == ["venv"]
    assert os.access(out, os.W_OK)
