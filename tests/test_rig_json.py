"""Rig JSON files: every damaged or invalid file is a runtime.InputError naming the file and
the field (dotted path), whatever its bytes; the schema file is the one description of the fields."""

from __future__ import annotations

import copy
import json
import random
from pathlib import Path

import numpy as np
import pytest

import runtime
from runtime.rig import Rig, nuscenes_default_rig
from runtime.schema import SCHEMA_DIR, check, load_schema

GOOD = nuscenes_default_rig(input_size=(64, 192)).to_dict()
HUGE = int("9" * 400)


def _load(tmp_path, doc=None, raw: bytes | None = None):
    path = tmp_path / "rig.json"
    path.write_bytes(raw if raw is not None else json.dumps(doc).encode())
    return path, Rig.from_json(path)


def _refused(tmp_path, doc=None, raw=None) -> runtime.InputError:
    with pytest.raises(runtime.InputError) as err:
        _load(tmp_path, doc, raw)
    assert err.value.file == str(tmp_path / "rig.json") and str(err.value).startswith(str(tmp_path / "rig.json") + ": ")
    return err.value


def _with(path: str, value):
    """GOOD with the value at `path` (a list of keys/indices) replaced."""
    doc = copy.deepcopy(GOOD)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


# The reproducers of issue 13, each with the field the error must name.
REPRODUCERS = {
    "400-digit int in a matrix": (
        ["cameras", 1, "cam2lidar", 1, 0],
        HUGE,
        "cameras[1].cam2lidar[1][0]",
        "finite number",
    ),
    "400-digit int as bot_pct_lim": (["crop_policy", "bot_pct_lim"], HUGE, "crop_policy.bot_pct_lim", "a list"),
    "bot_pct_lim 0.1": (["crop_policy", "bot_pct_lim"], 0.1, "crop_policy.bot_pct_lim", "a list"),
    "bot_pct_lim null": (["crop_policy", "bot_pct_lim"], None, "crop_policy.bot_pct_lim", "a list"),
    "bot_pct_lim 'abc'": (["crop_policy", "bot_pct_lim"], "abc", "crop_policy.bot_pct_lim", "a list"),
    "bot_pct_lim [[0], 0]": (["crop_policy", "bot_pct_lim"], [[0], 0], "crop_policy.bot_pct_lim[0]", "a number"),
    "bot_pct_lim of 1": (["crop_policy", "bot_pct_lim"], [0, 1], "crop_policy.bot_pct_lim[1]", "a number < 1"),
    "bot_pct_lim of 3 items": (["crop_policy", "bot_pct_lim"], [0, 0, 0], "crop_policy.bot_pct_lim", "2 items"),
    "version true": (["version"], True, "version", "an integer"),
    "version 1.0": (["version"], 1.0, "version", "an integer"),
    "boolean in cam2lidar": (["cameras", 1, "cam2lidar", 1, 0], True, "cameras[1].cam2lidar[1][0]", "a number"),
    "numeric string in intrinsics": (
        ["cameras", 0, "intrinsics", 0, 0],
        "1266",
        "cameras[0].intrinsics[0][0]",
        "a number",
    ),
    "image_size of 10^30": (["cameras", 2, "image_size", 1], 10**30, "cameras[2].image_size[1]", "<= 16384"),
    "image_size 1.5": (["cameras", 2, "image_size", 0], 1.5, "cameras[2].image_size[0]", "an integer"),
    "input_size 0": (["input_size", 0], 0, "input_size[0]", ">= 1"),
    "translation of 1e300": (["lidar2ego", 0, 3], 1e300, "lidar2ego[0][3]", "<= 100000"),
    "empty camera name": (["cameras", 3, "name"], "", "cameras[3].name", "characters"),
    "cameras empty": (["cameras"], [], "cameras", "1 to 64 items"),
    "rig a list": ([], None, "(document)", "an object"),
    "negative focal": (["cameras", 0, "intrinsics", 1, 1], -5.0, "cameras[0].intrinsics", "positive focal"),
    "non-rigid cam2lidar": (["cameras", 4, "cam2lidar", 0, 0], 0.5, "cameras[4].cam2lidar", "not orthonormal"),
    "duplicate camera name": (["cameras", 5, "name"], "CAM_FRONT", "cameras[5].name", "already the name"),
}


@pytest.mark.parametrize("name", sorted(REPRODUCERS))
def test_reproducer_is_refused_naming_file_and_field(tmp_path, name):
    path, value, field, words = REPRODUCERS[name]
    doc = [GOOD] if not path else _with(path, value)
    err = _refused(tmp_path, doc)
    assert err.field == field and words in str(err), str(err)


@pytest.mark.parametrize(
    "raw, words",
    [
        (b'{"format": "sparse4d-edge/rig", "format": "x"}', "unique keys"),
        (b'{"version": NaN}', "finite numbers, got NaN"),
        (b'{"version": -Infinity}', "finite numbers, got -Infinity"),
        (b'{"version": 1e999}', "overflows a float64"),
        (b"\xff\xfe{}", "UTF-8"),
        (b"", "invalid JSON"),
        (b'{"a": [' * 20 + b"1" + b"]}" * 20, "format: expected this key, missing"),  # valid JSON, not a rig
        (b"[" * 100000, "RecursionError"),
        (b'{"x": ' + b"9" * 5000 + b"}", "UTF-8 JSON"),  # past Python's int digit limit
    ],
)
def test_bytes_that_are_not_strict_json_are_refused_naming_the_file(tmp_path, raw, words):
    err = _refused(tmp_path, raw=raw)
    assert words in str(err), str(err)


def test_a_directory_or_a_huge_file_is_refused_and_a_missing_file_is_not_found(tmp_path):
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(runtime.InputError, match="regular file"):
        Rig.from_json(tmp_path / "dir.json")
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(5 << 20)
    with pytest.raises(runtime.InputError, match="at most"):
        Rig.from_json(big)
    with pytest.raises(FileNotFoundError):
        Rig.from_json(tmp_path / "nope.json")


def test_the_written_rig_passes_the_schema_and_round_trips(tmp_path):
    rig = nuscenes_default_rig(input_size=(64, 192))
    rig.to_json(tmp_path / "rig.json")
    check(json.loads((tmp_path / "rig.json").read_text()), load_schema("rig"))
    back = Rig.from_json(tmp_path / "rig.json")
    np.testing.assert_array_equal(back.lidar2img(), rig.lidar2img())


def test_the_schema_file_states_the_limits_the_loader_applies():
    schema = json.loads((SCHEMA_DIR / "rig.schema.json").read_text())
    size = schema["$defs"]["size"]["items"]
    assert (size["type"], size["minimum"], size["maximum"]) == ("integer", 1, 16384)
    lim = schema["properties"]["crop_policy"]["properties"]["bot_pct_lim"]
    assert (lim["minItems"], lim["maxItems"], lim["items"]["minimum"], lim["items"]["exclusiveMaximum"]) == (2, 2, 0, 1)
    assert schema["additionalProperties"] is False


def test_a_schema_with_a_keyword_the_checker_does_not_apply_is_an_error(tmp_path, monkeypatch):
    (tmp_path / "x.schema.json").write_text(json.dumps({"type": "object", "propertyNames": {"maxLength": 3}}))
    monkeypatch.setattr("runtime.schema.SCHEMA_DIR", tmp_path)
    with pytest.raises(RuntimeError, match="propertyNames"):
        load_schema.__wrapped__("x")


def test_input_error_is_a_value_error_that_pickles_with_its_fields():
    import pickle

    err = runtime.InputError("cameras[1].name", "expected a string, got 3", "rig.json")
    back = pickle.loads(pickle.dumps(err))
    assert isinstance(back, ValueError) and (back.file, back.field, str(back)) == (err.file, err.field, str(err))
    assert str(err) == "rig.json: cameras[1].name: expected a string, got 3"


# ----------------------------------------------------------------------------- fuzz

ODD_VALUES = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2**31,
    2**63,
    HUGE,
    -HUGE,
    0.5,
    -0.0,
    1e308,
    -1e308,
    5e-324,
    "",
    "x",
    "1",
    "NaN",
    [],
    [0],
    [[]],
    {},
    {"a": 1},
    [1, 2, 3, 4],
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
]


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _mutate_doc(rng: random.Random) -> bytes:
    doc = copy.deepcopy(GOOD)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        paths = [p for p in _paths(doc) if p]
        path = rng.choice(paths)
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        op = rng.random()
        if op < 0.6:
            parent[path[-1]] = copy.deepcopy(rng.choice(ODD_VALUES))
        elif op < 0.75:
            del parent[path[-1]]
        elif op < 0.85 and isinstance(parent, dict):
            parent[rng.choice(["extra", "Version", "name ", "cameras"])] = rng.choice(ODD_VALUES)
        elif isinstance(parent[path[-1]], (int, float)) and not isinstance(parent[path[-1]], bool):
            parent[path[-1]] = parent[path[-1]] * rng.choice([-1, 1e6, 1 + 1e-3, 0])
        else:
            parent[path[-1]] = [parent[path[-1]]]
    return json.dumps(doc).encode()


def _mutate_bytes(rng: random.Random) -> bytes:
    data = bytearray(json.dumps(GOOD, indent=1).encode())
    for _ in range(rng.randint(1, 4)):
        op, i = rng.random(), rng.randrange(len(data))
        if op < 0.4:
            data[i] ^= 1 << rng.randrange(8)
        elif op < 0.6:
            del data[i : i + rng.randint(1, 50)]
        elif op < 0.8:
            data[i:i] = bytes(rng.choice(b'0123456789.eE-+[]{},:"tfn \\\xff') for _ in range(rng.randint(1, 8)))
        else:
            data = data[:i]
        if not data:
            break
    return bytes(data)


def _fuzz(tmp_path, seed: int, cases: int) -> dict:
    rng = random.Random(seed)
    outcomes = {"refused": 0, "loaded": 0}
    for case in range(cases):
        raw = _mutate_doc(rng) if case % 2 == 0 else _mutate_bytes(rng)
        path = tmp_path / "rig.json"
        path.write_bytes(raw)
        try:
            rig = Rig.from_json(path)
        except runtime.InputError as exc:
            assert exc.file == str(path) and str(exc).startswith(f"{path}: "), (case, str(exc))
            outcomes["refused"] += 1
            continue
        except Exception as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case} (seed {seed}): {type(exc).__name__} escaped Rig.from_json: {exc}\n{raw[:300]!r}")
        # Accepted: then it is a rig the runtime can use, with finite projections.
        assert np.isfinite(rig.lidar2img()).all(), case
        outcomes["loaded"] += 1
    return outcomes


def test_fuzzed_rig_files_give_input_error_or_a_valid_rig(tmp_path):
    outcomes = _fuzz(tmp_path, seed=13, cases=250)
    assert outcomes["refused"] > 190, outcomes  # nearly every mutation breaks something


@pytest.mark.slow
def test_fuzzed_rig_files_give_input_error_or_a_valid_rig_many_seeds(tmp_path):
    for seed in range(10):
        _fuzz(tmp_path, seed=1000 + seed, cases=500)


def test_the_docs_show_the_schema_file_itself():
    """docs/runtime.md includes the schema file (pymdownx.snippets), so the page cannot drift from it;
    tests/test_readme.py builds the site and finds every line of the file on the page."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "runtime.md").read_text()  # the checkout's docs
    block = page.split('??? note "runtime/schemas/rig.schema.json"', 1)[1].split("```json\n", 1)[1]
    assert block.split("\n", 1)[0].strip() == '--8<-- "runtime/schemas/rig.schema.json"'
    assert (SCHEMA_DIR / "rig.schema.json").is_file()
