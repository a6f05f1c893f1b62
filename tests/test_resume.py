"""runtime.apps.resume: input identities, the reasons a result is not trusted, and the plan of a run
(no model needed; the runs themselves are tested in test_run, test_bag and test_fleet)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from runtime.apps import UsageError, plural
from runtime.apps.resume import (
    ENDS_BYTES,
    Plan,
    Untrusted,
    differences,
    ends_sha256,
    input_identity,
    plan_out,
    unit_state,
)
from runtime.instance_bank import InstanceBankConfig


def test_plural():
    assert [plural(n, "scene") for n in (0, 1, 2)] == ["0 scenes", "1 scene", "2 scenes"]
    assert plural(1, "box", "boxes") == "1 box" and plural(3, "retry", "retries") == "3 retries"


def test_a_file_changed_in_its_last_mib_is_another_input_and_the_reason_names_what_differs(tmp_path):
    bag = tmp_path / "drive.mcap"
    bag.write_bytes(b"a" * (3 * ENDS_BYTES))
    before = input_identity(bag)
    assert before["path"] == str(bag.resolve()) and before["size"] == 3 * ENDS_BYTES
    st = bag.stat()
    bag.write_bytes(b"a" * (3 * ENDS_BYTES - 1) + b"b")  # same size, same mtime, another last byte
    os.utime(bag, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert differences(before, input_identity(bag)) == ["first and last MiB differ"]
    bag.write_bytes(b"a" * 10)
    os.utime(bag, ns=(st.st_atime_ns, st.st_mtime_ns + 1))
    changes = differences(before, input_identity(bag))
    assert changes[0] == f"size {3 * ENDS_BYTES} -> 10"
    assert changes[1] == f"modified {st.st_mtime_ns} -> {st.st_mtime_ns + 1}"  # within a millisecond: in ns
    assert changes[2:] == ["first and last MiB differ"]
    # the middle of a large file is not hashed (its size and modification time stand for it)
    big = tmp_path / "big"
    big.write_bytes(b"x" * (3 * ENDS_BYTES))
    h = ends_sha256(big)
    with open(big, "r+b") as f:
        f.seek(ENDS_BYTES + 5)
        f.write(b"y")
    assert ends_sha256(big) == h


def test_a_rosbag2_folder_names_each_file(tmp_path):
    folder = tmp_path / "drive"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("m")
    (folder / "drive_0.mcap").write_bytes(b"0")
    (folder / ".hidden").write_text("never part of the bag")
    before = input_identity(folder)
    assert sorted(before["files"]) == ["drive_0.mcap", "metadata.yaml"]
    (folder / "drive_1.mcap").write_bytes(b"1")
    assert differences(before, input_identity(folder)) == ["drive_1.mcap absent -> present"]


class FakeUnits:
    """Units whose stored records are given by hand."""

    noun = "bag"
    settings: dict = {}

    def __init__(self, stored: dict):
        self._stored = stored

    def label(self, name):
        return f"{name}.mcap"

    def identity(self, name):
        return {"path": f"/b/{name}.mcap", "size": 10}

    def stored(self, out_dir, name):
        got = self._stored.get(name)
        if isinstance(got, Exception):
            raise got
        return got

    def results(self, out_dir, names):
        return [Path(out_dir) / n for n in names]

    def temporaries(self, out_dir):
        return []

    def run_record(self, plan):
        return {}


def test_unit_states(tmp_path):
    settings = {"tracking": "paper"}
    ident = {"path": "/b/x.mcap", "size": 10}

    def rec(**kw):
        return {"input": ident, "settings": settings, "clean": True, "damage": None, **kw}

    def state(stored):
        return unit_state(FakeUnits({"x": stored}), tmp_path, "x", settings, ident)

    assert state(None).kind == "new"
    assert state(rec()).kind == "done"
    s = state(rec(input={"path": "/b/x.mcap", "size": 7}))
    assert (s.kind, s.reason) == ("rerun", "changed since its result (size 7 -> 10)")
    s = state(rec(clean=False, damage="x.mcap: cut"))
    assert (s.kind, s.reason) == ("rerun", "its last run did not finish cleanly (x.mcap: cut)")
    s = state(Untrusted("its result is incomplete"))
    assert (s.kind, s.reason) == ("rerun", "its result is incomplete")
    assert state({"settings": settings}).kind == "rerun"  # a record without its input
    s = state(rec(settings={"tracking": "official"}))
    assert (s.kind, s.conflict) == ("conflict", ("tracking", "official", "paper"))


def test_the_plan_refuses_other_settings_naming_what_to_delete(tmp_path, monkeypatch):
    from runtime.apps import resume

    monkeypatch.setattr(resume, "run_settings", lambda *a, **k: {"tracking": "paper"})
    ok = {"input": {"path": "/b/a.mcap", "size": 10}, "settings": {"tracking": "paper"}, "clean": True}
    units = FakeUnits({"a": ok, "b": None, "c": {**ok, "input": {"path": "/b/c.mcap", "size": 9}}})
    plan = plan_out(tmp_path, tmp_path, units, InstanceBankConfig(), ["a", "b", "c"])
    assert isinstance(plan, Plan) and plan.done == {"a"} and plan.todo == ["b", "c"]
    assert plan.rerun == {"c": "changed since its result (size 9 -> 10)"}  # b has no result: not a rerun
    other = {**ok, "settings": {"tracking": "official"}}
    with pytest.raises(UsageError) as e:
        plan_out(tmp_path, tmp_path, FakeUnits({"a": other, "b": other}), InstanceBankConfig(), ["a", "b"])
    assert str(e.value) == (
        f"--out: {tmp_path} holds 2 bags made with tracking = 'official', not 'paper'; use another --out "
        f"(or delete {tmp_path / 'a'} and {tmp_path / 'b'})"
    )
    record = plan.record("b", damage="b.mcap: cut")
    assert record == {
        "input": {"path": "/b/b.mcap", "size": 10},
        "settings": {"tracking": "paper"},
        "clean": False,
        "damage": "b.mcap: cut",
    }
    assert json.loads(json.dumps(record)) == record
