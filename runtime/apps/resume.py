"""When a unit of work of sparse4d-run (a scene of a dataset, a recording) counts as done in OUT.

    plan = prepare_out(OUT, model_dir, units, bank, names, mode)   # OUT/run.json; done / rerun (why)
    ... run plan.todo, store plan.record(name) with each unit's result ...

Each result carries a completion record (the `completion` key of the scene file, or of a bag's
summary.json):

    {"input": what the unit read, "settings": what shapes its output, "clean": bool, "damage": str | None}

- input: the identity of the unit's input, taken before it runs. A bag: its resolved path and, for each
  file, size, modification time (ns) and the SHA-256 of its first and last MiB (`input_identity`). A
  scene: its keyframes (count, tokens), the SHA-256 of its table records (sample, sample_data,
  calibrated_sensor, ego_pose of every channel) and of its image files' sizes and modification times.
- settings: `run_settings` (model manifest SHA-256, tracking, the duplicate distances where duplicate
  suppression is on, backend, precision, head precision) and
  what the kind of unit adds (bags: the decode reduction and the bag rig's SHA-256).
- clean: False when the unit ended early (a damaged bag; `damage` says where).

A unit is done (skipped) only when its record is there, reads whole, names the same input now and the
run was clean. Anything else (no result, an older version's result without a record, a result cut
short, a changed input, another input under the same name, a damaged run) is rerun, and the reason is
printed ("drive.mcap: changed since its result (size 123 -> 456), rerun"). A result made with other
settings is refused (UsageError naming the setting) rather than replaced or mixed.

The kinds of units (runtime.apps.scenes.DatasetScenes, runtime.apps.bag_runner.BagSet) give: noun, settings,
label(name), identity(name), stored(out_dir, name) (the record, None when there is no result, Untrusted
naming why a result cannot be trusted), results(out_dir, names) (the paths to delete to start over),
temporaries(out_dir) and run_record(plan) (what OUT/run.json says of the input).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from runtime.apps import UsageError, plural
from runtime.backends import DEFAULT_MODE, Mode
from runtime.errors import Sparse4DError
from runtime.instance_bank import InstanceBankConfig
from runtime.jsonio import write_json
from runtime.manifest import manifest_path, sha256_of

RUN_FILE = "run.json"
RUN_FORMAT = "sparse4d-edge/run"
RECORD_KEY = "completion"
ENDS_BYTES = 1 << 20  # the head and the tail of a file that its identity hashes

# How a key of an identity or a record reads in a reason.
_LABELS = {
    "mtime_ns": "modified",
    "ends_sha256": "first and last MiB",
    "tokens_sha256": "keyframe tokens",
    "records_sha256": "table records",
    "files_sha256": "image files (sizes, modification times)",
    "files": "",
}


class Untrusted(Sparse4DError):
    """A result in OUT that cannot be trusted; the message says why (read after "NAME: ")."""


class Units(Protocol):
    """One kind of unit of work (see the module docstring)."""

    noun: str
    settings: dict

    def label(self, name: str) -> str: ...

    def identity(self, name: str) -> dict: ...

    def stored(self, out_dir: Path, name: str) -> dict | None: ...

    def results(self, out_dir: Path, names: list[str]) -> list[Path]: ...

    def temporaries(self, out_dir: Path) -> list[Path]: ...

    def run_record(self, plan: Plan) -> dict: ...


# -- identities ----------------------------------------------------------------------------------


def sha256_json(obj) -> str:
    """The SHA-256 of obj as canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def ends_sha256(path, n: int = ENDS_BYTES) -> str:
    """The SHA-256 of a file's first and last n bytes (the whole file when it is under 2n)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size <= 2 * n:
            h.update(f.read())
        else:
            h.update(f.read(n))
            f.seek(size - n)
            h.update(f.read(n))
    return h.hexdigest()


def file_identity(path, mtime: bool = True) -> dict:
    """{size, mtime_ns (mtime=True), ends_sha256} of one file."""
    st = os.stat(path)
    out: dict = {"size": st.st_size}
    if mtime:
        out["mtime_ns"] = st.st_mtime_ns
    out["ends_sha256"] = ends_sha256(path)
    return out


def input_identity(path) -> dict:
    """The identity of an input file or folder (a rosbag2 folder): {path (resolved), size, mtime_ns,
    ends_sha256} of a file, {path, files: {name: {size, mtime_ns, ends_sha256}}} of a folder (its
    files, hidden ones left out)."""
    p = Path(path).resolve()
    if not p.is_dir():
        return {"path": str(p), **file_identity(p)}
    files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
    return {"path": str(p), "files": {f.name: file_identity(f) for f in files}}


def _show(key: str, value) -> str:
    if value is None:
        return "absent"
    if isinstance(value, dict):
        return "present"
    if key == "mtime_ns" and isinstance(value, int):
        return datetime.datetime.fromtimestamp(value / 1e9).isoformat(sep=" ", timespec="milliseconds")
    return str(value)


def differences(old, new, prefix: str = "") -> list[str]:
    """What differs from identity `old` to `new`, one phrase each: "size 123 -> 456", "modified
    2026-01-01 10:00:00.000 -> ...", "first and last MiB differ", "x.mcap absent -> present"."""
    was: dict = old if isinstance(old, dict) else {}
    now: dict = new if isinstance(new, dict) else {}
    out = []
    for key in dict.fromkeys([*now, *was]):
        a, b = was.get(key), now.get(key)
        if a == b:
            continue
        label = _LABELS.get(key, key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{label} " if label else prefix)
        elif key.endswith("sha256") and a is not None and b is not None:
            out.append(f"{prefix}{label} differ")
        else:
            shown = (_show(key, a), _show(key, b))
            if shown[0] == shown[1]:  # two times within a millisecond
                shown = (str(a), str(b))
            out.append(f"{prefix}{label} {shown[0]} -> {shown[1]}")
    return out


# -- settings and plans --------------------------------------------------------------------------


def model_key(model_dir: Path) -> str:
    """The SHA-256 of a model folder's manifest.json (UsageError naming --model when there is none)."""
    path = manifest_path(model_dir, "--model", UsageError)
    return sha256_of(path)


def run_settings(model_dir, bank: InstanceBankConfig, mode: Mode = DEFAULT_MODE) -> dict:
    """The settings that shape every unit's output: model manifest SHA-256, the bank's tracking (and
    its duplicate distances, only where suppression is on: a result of an older version matches),
    backend, precision, head precision."""
    settings: dict = {"model_manifest_sha256": model_key(Path(model_dir)), "tracking": bank.tracking}
    if bank.duplicate_distance_m is not None:
        settings["duplicate_distance_m"] = list(bank.duplicate_distance_m)
    return {
        **settings,
        "backend": mode.backend,
        "precision": mode.precision or "the model's",
        "head_precision": mode.head_precision or "default",
    }


@dataclass
class Plan:
    """What OUT holds for the units `names` of a run: done (a true match: skipped), rerun (name -> why its
    result is not trusted) and the rest (no result); inputs: each unit's identity, taken now."""

    noun: str
    settings: dict
    names: list[str]
    inputs: dict[str, dict] = field(default_factory=dict)
    done: set[str] = field(default_factory=set)
    rerun: dict[str, str] = field(default_factory=dict)

    @property
    def todo(self) -> list[str]:
        return [n for n in self.names if n not in self.done]

    def record(self, name: str, damage: str | None = None) -> dict:
        """The completion record of unit `name` as this run leaves it (damage: where it ended early)."""
        return {"input": self.inputs[name], "settings": self.settings, "clean": damage is None, "damage": damage}


@dataclass
class _State:
    kind: str  # "new" (no result), "done", "rerun" or "conflict" (made with other settings)
    reason: str = ""
    conflict: tuple = ()  # (setting, recorded value, this run's value)


def unit_state(units: Units, out_dir, name: str, settings: dict, identity: dict) -> _State:
    """How unit `name`'s result in OUT compares with what this run would write."""
    try:
        record = units.stored(Path(out_dir), name)
    except Untrusted as e:
        return _State("rerun", str(e))
    if record is None:
        return _State("new")
    if not isinstance(record, dict) or not isinstance(record.get("input"), dict):
        return _State("rerun", "its completion record is not one")
    old = record.get("settings")
    old = old if isinstance(old, dict) else {}
    for key in dict.fromkeys([*settings, *old]):
        if old.get(key) != settings.get(key):
            return _State("conflict", conflict=(key, old.get(key), settings.get(key)))
    changes = differences(record["input"], identity)
    if changes:
        return _State("rerun", f"changed since its result ({', '.join(changes)})")
    if record.get("clean") is not True:
        return _State("rerun", f"its last run did not finish cleanly ({record.get('damage') or 'no reason recorded'})")
    return _State("done")


def _and(items) -> str:
    items = [str(i) for i in items]
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} and {items[-1]}"


def plan_out(out_dir, model_dir, units: Units, bank: InstanceBankConfig, names, mode: Mode = DEFAULT_MODE) -> Plan:
    """The Plan of a run of units `names` into OUT; reads only. UsageError when OUT holds a result of
    these units made with other settings (named, with what to delete to start over)."""
    out_dir = Path(out_dir)
    plan = Plan(units.noun, {**run_settings(model_dir, bank, mode), **units.settings}, list(names))
    conflicts = []
    for name in plan.names:
        plan.inputs[name] = units.identity(name)
        state = unit_state(units, out_dir, name, plan.settings, plan.inputs[name])
        if state.kind == "done":
            plan.done.add(name)
        elif state.kind == "rerun":
            plan.rerun[name] = state.reason
        elif state.kind == "conflict":
            conflicts.append((name, state.conflict))
    if conflicts:
        key, old, new = conflicts[0][1]
        paths = units.results(out_dir, [n for n, _ in conflicts])
        raise UsageError(
            f"--out: {out_dir} holds {plural(len(conflicts), units.noun)} made with {key} = {old!r}, not {new!r}; "
            f"use another --out (or delete {_and(paths)})"
        )
    return plan


def write_run_file(out_dir, plan: Plan, units: Units) -> None:
    """Remove the temporary files a killed run left (never trusted) and write OUT/run.json: the
    settings and what the run reads (units.run_record). Idempotent."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in units.temporaries(out_dir):
        stale.unlink(missing_ok=True)
    write_json(out_dir / RUN_FILE, {"format": RUN_FORMAT, **plan.settings, **units.run_record(plan)})


def prepare_out(out_dir, model_dir, units: Units, bank: InstanceBankConfig, names, mode: Mode = DEFAULT_MODE) -> Plan:
    """plan_out, then write_run_file: OUT ready for the run -> its Plan."""
    plan = plan_out(out_dir, model_dir, units, bank, names, mode)
    write_run_file(out_dir, plan, units)
    return plan


def rerun_lines(plan: Plan, units: Units) -> list[str]:
    """The progress line of each unit that is rerun: "LABEL: WHY, rerun"."""
    return [f"{units.label(n)}: {plan.rerun[n]}, rerun" for n in plan.names if n in plan.rerun]
