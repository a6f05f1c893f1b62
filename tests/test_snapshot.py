"""Saved Session state (Session.save/load, load_state_dict): every damaged or invalid state is a
runtime.InputError naming the file and the key, whatever its bytes, and a refused load leaves
the Session exactly as it was.

No model is needed: the Session's loader only uses the engine's sizes, and the bank is filled by
committing random head outputs (the bank's own commit, as a frame would).
"""

from __future__ import annotations

import io
import pickle
import random
import zipfile

import numpy as np
import pytest

import runtime
from runtime.instance_bank import MAX_NEXT_ID

N, NT, C, CLASSES = 900, 600, 256, 10


class SizesOnly:
    """The engine attributes a Session reads at construction; no graph is ever run here."""

    num_cams, image_size, num_anchor, num_temp_instances = 6, (64, 192), N, NT
    class_names = tuple(f"class{i}" for i in range(CLASSES))


def _pose(x: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, 2.0, 0.5)
    return m


def _outputs(rng) -> dict:
    return {
        "instance_feature": rng.standard_normal((1, N, C)).astype(np.float32),
        "anchor": rng.standard_normal((1, N, 11)).astype(np.float32),
        "classification": rng.standard_normal((1, N, CLASSES)).astype(np.float32),
        "quality": rng.standard_normal((1, N, 2)).astype(np.float32),
    }


def stepped_session(frames: int = 3, seed: int = 0) -> runtime.Session:
    """A Session whose bank went through `frames` frames (ids carried, confidences decayed)."""
    rng = np.random.default_rng(seed)
    s = runtime.Session(SizesOnly())
    for k in range(frames):
        t, pose = 100.0 + 0.5 * k, _pose(k)
        temporal = s.bank.get(t, pose)
        s.bank.commit(t, pose, temporal, **_outputs(rng))
    return s


@pytest.fixture(scope="module")
def good_state() -> dict:
    return stepped_session().state_dict()


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        np.asarray(a[k]).tobytes() == np.asarray(b[k]).tobytes() and np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
        for k in a
    )


def _refused_dict(state: dict, field: str, words: str) -> None:
    s = stepped_session(frames=2, seed=1)
    before = s.state_dict()
    with pytest.raises(runtime.InputError) as err:
        s.load_state_dict(state)
    assert err.value.field == field and words in str(err.value), str(err.value)
    assert same_state(s.state_dict(), before)


def _edit(state: dict, key: str, fn) -> dict:
    out = {k: np.array(v, copy=True) for k, v in state.items()}
    out[key] = fn(out[key])
    return out


def _set(index, value):
    def fn(a):
        a[index] = value
        return a

    return fn


# --------------------------------------------------------------- the reproducers of issue 13


def test_one_nan_in_cached_feature_is_refused(good_state):
    _refused_dict(
        _edit(good_state, "bank.cached_feature", _set((3, 17), np.nan)),
        "bank.cached_feature",
        "expected finite values, got np.float32(nan) at [3, 17] (1 of 153600 not finite)",
    )


def test_all_nan_cached_anchor_is_refused(good_state):
    _refused_dict(
        _edit(good_state, "bank.cached_anchor", lambda a: np.full_like(a, np.nan)),
        "bank.cached_anchor",
        f"({NT * 11} of {NT * 11} not finite)",
    )


@pytest.mark.parametrize("key", ["bank.confidence", "bank.temp_confidence"])
def test_inf_or_out_of_range_confidence_is_refused(good_state, key):
    _refused_dict(_edit(good_state, key, _set(0, np.inf)), key, "expected finite values")
    _refused_dict(_edit(good_state, key, _set(-1, np.float32(-0.5))), key, "expected confidences in [0, 1]")
    _refused_dict(_edit(good_state, key, _set(0, np.float32(1.5))), key, "expected confidences in [0, 1]")


def test_unsorted_cached_confidence_is_refused(good_state):
    _refused_dict(_edit(good_state, "bank.confidence", lambda a: a[::-1].copy()), "bank.confidence", "non-increasing")


def test_duplicate_carried_ids_are_refused(good_state):
    ids = good_state["bank.instance_id"]
    carried = np.flatnonzero(ids >= 0)
    assert carried.size >= 2
    _refused_dict(
        _edit(good_state, "bank.instance_id", _set(carried[1], ids[carried[0]])),
        "bank.instance_id",
        f"expected unique carried ids, got id {ids[carried[0]]} 2 times",
    )


@pytest.mark.parametrize("next_id", [2**63 - 1, MAX_NEXT_ID + 1, -1])
def test_next_id_out_of_range_is_refused(good_state, next_id):
    _refused_dict(
        _edit(good_state, "bank.next_id", lambda a: np.array(next_id, np.int64)),
        "bank.next_id",
        f"expected an int in 0..{MAX_NEXT_ID}, got {next_id}",
    )


def test_a_state_near_the_id_limit_loads_and_keeps_issuing_ids(good_state):
    s = runtime.Session(SizesOnly())
    s.load_state_dict(_edit(good_state, "bank.next_id", lambda a: np.array(MAX_NEXT_ID, np.int64)))
    rng = np.random.default_rng(5)
    t, pose = 102.0, _pose(3)
    s.bank.commit(t, pose, s.bank.get(t, pose), **_outputs(rng))  # no OverflowError
    assert MAX_NEXT_ID <= s.bank.next_id < 2**63 - N


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_timestamp_is_refused(good_state, value):
    _refused_dict(_edit(good_state, "bank.timestamp", lambda a: np.array(value)), "bank.timestamp", "finite")


def test_non_rigid_pose_is_refused(good_state):
    _refused_dict(_edit(good_state, "bank.lidar2global", _set((0, 0), 2.0)), "bank.lidar2global", "not orthonormal")


@pytest.mark.parametrize(
    "key, value, field, words",
    [
        ("format", np.array(["sparse4d-edge-session"] * 2), "format", "got shape (2,)"),
        ("format", np.array(b"sparse4d-edge-session"), "format", "expected 'sparse4d-edge-session'"),
        ("version", np.array(2), "version", "expected 1, got 2"),
        ("version", np.array(1.0), "version", "expected 1"),
        ("tracking", np.array("official"), "tracking", "expected 'paper', got 'official'"),
        (
            "bank.cached_feature",
            np.zeros((NT, C), np.float64),
            "bank.cached_feature",
            "float32, got (600, 256) float64",
        ),
        ("bank.instance_id", np.zeros(N, np.int32), "bank.instance_id", "int64, got (900,) int32"),
        ("bank.has_cache", [[1, 2], [3]], "bank.has_cache", "expected an array"),
    ],
)
def test_wrong_typed_entries_are_refused(good_state, key, value, field, words):
    _refused_dict(dict(good_state, **{key: value}), field, words)


def test_unknown_and_missing_keys_are_refused(good_state):
    _refused_dict(dict(good_state, extra=np.array(1)), "extra", "unknown ['extra']")
    _refused_dict(
        {k: v for k, v in good_state.items() if k != "bank.next_id"}, "bank.next_id", "missing ['bank.next_id']"
    )
    _refused_dict([1, 2], None, "expected a mapping")


def test_an_empty_state_with_leftover_values_is_refused(good_state):
    empty = runtime.Session(SizesOnly()).state_dict()
    _refused_dict(dict(empty, **{"bank.next_id": np.array(7, np.int64)}), "bank.next_id", "has_cache False")
    s = stepped_session()
    s.load_state_dict(empty)
    assert not s.bank.has_cache


def _refused_file(path, field, words):
    s = stepped_session(frames=2, seed=1)
    before = s.state_dict()
    with pytest.raises(runtime.InputError) as err:
        s.load(path)
    assert err.value.file == str(path) and str(err.value).startswith(f"{path}: "), str(err.value)
    assert err.value.field == field and words in str(err.value), str(err.value)
    assert same_state(s.state_dict(), before)


def test_a_nan_in_a_saved_file_is_refused_naming_the_file_and_key(tmp_path, good_state):
    s = runtime.Session(SizesOnly())
    s.load_state_dict(good_state)
    s.save(tmp_path / "state.npz")
    state = dict(np.load(tmp_path / "state.npz"))
    state["bank.cached_feature"][0, 0] = np.nan
    np.savez(tmp_path / "bad.npz", **state)
    _refused_file(tmp_path / "bad.npz", "bank.cached_feature", "expected finite values")


def test_damaged_files_are_refused_naming_the_file(tmp_path, good_state):
    s = runtime.Session(SizesOnly())
    s.load_state_dict(good_state)
    s.save(tmp_path / "state.npz")
    data = (tmp_path / "state.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    _refused_file(tmp_path / "truncated.npz", None, "unreadable file (BadZipFile")
    (tmp_path / "empty.npz").write_bytes(b"")
    _refused_file(tmp_path / "empty.npz", None, "unreadable file")
    (tmp_path / "noise.npz").write_bytes(np.random.default_rng(0).bytes(5000))
    _refused_file(tmp_path / "noise.npz", None, "unreadable file")
    flipped = bytearray(data)
    offset = data.index(b"bank.cached_feature.npy") + 200  # inside that member's data
    flipped[offset] ^= 0x10
    (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
    _refused_file(tmp_path / "flipped.npz", "bank.cached_feature", "unreadable array (BadZipFile: Bad CRC-32")
    np.save(tmp_path / "array.npy", np.zeros(3))
    _refused_file(tmp_path / "array.npy", None, "expected an .npz archive")


def test_pickled_objects_and_oversized_members_are_refused_before_reading(tmp_path, good_state):
    def write(name, entries):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for key, blob in entries.items():
                zf.writestr(key + ".npy", blob)
        (tmp_path / name).write_bytes(buf.getvalue())
        return tmp_path / name

    def npy(a):
        b = io.BytesIO()
        np.lib.format.write_array(b, a, allow_pickle=True)
        return b.getvalue()

    entries = {k: npy(np.asarray(v)) for k, v in good_state.items()}
    _refused_file(
        write("pickle.npz", dict(entries, format=npy(np.array([{"x": 1}], dtype=object)))),
        "format",
        "object arrays are never loaded",
    )
    _refused_file(write("big.npz", dict(entries, version=npy(np.zeros(10_000)))), "version", "expected at most")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    _refused_file(
        write("claims.npz", dict(entries, version=header.getvalue())), "version", "header for shape (1000000000000,)"
    )
    _refused_file(write("extra.npz", dict(entries, evil=npy(np.zeros(1)))), "evil", "expected only the members")
    del entries["bank.next_id"]
    _refused_file(write("missing.npz", entries), "bank.next_id", "missing")
    assert pickle.loads(pickle.dumps(runtime.InputError("a", "b", "c"))).field == "a"


def test_save_writes_exactly_the_path_and_round_trips(tmp_path, good_state):
    s = runtime.Session(SizesOnly())
    s.load_state_dict(good_state)
    s.save(tmp_path / "snapshot.state")  # no ".npz" appended
    assert sorted(p.name for p in tmp_path.iterdir()) == ["snapshot.state"]
    other = runtime.Session(SizesOnly())
    other.load(tmp_path / "snapshot.state")
    assert same_state(other.state_dict(), good_state)
    with pytest.raises(FileNotFoundError):
        other.load(tmp_path / "nope.npz")


# ----------------------------------------------------------------------------- fuzz


def _mutate_array(rng: random.Random, nprng, state: dict) -> dict:
    out = {k: np.array(v, copy=True) for k, v in state.items()}
    key = rng.choice(sorted(out))
    a = out[key]
    op = rng.randrange(10)
    if op == 0 and a.size and a.dtype.kind == "f":
        a.reshape(-1)[rng.randrange(a.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e30, -1.0, 2.0])
    elif op == 1 and a.dtype.kind != "U":
        out[key] = a.astype(rng.choice([np.float32, np.float64, np.int32, np.int64, bool, np.uint8]))
    elif op == 2:
        out[key] = a.reshape(-1)[: max(0, a.size - rng.randint(1, 3))]
    elif op == 3:
        out[key] = np.array(rng.choice([None, "x", 3, 2.5, [1, 2]]), dtype=object if rng.random() < 0.5 else None)
    elif op == 4:
        del out[key]
    elif op == 5:
        out[rng.choice(["bank.extra", "Format", "bank."])] = np.zeros(2)
    elif op == 6 and a.size and a.dtype.kind in "iu":
        a.reshape(-1)[rng.randrange(a.size)] = rng.choice([-2, -1, 0, 1, 599, 900, 2**31, 2**62, 2**63 - 1])
    elif op == 7 and a.size:
        out[key] = nprng.permutation(a.reshape(-1)).reshape(a.shape)
    elif op == 8:
        out[key] = np.stack([a, a])
    else:
        out[key] = np.array(rng.choice(["sparse4d-edge-session", "paper", "official", ""]))
    return out


def _mutate_file(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        op, i = rng.random(), rng.randrange(len(b))
        if op < 0.5:
            b[i] ^= 1 << rng.randrange(8)
        elif op < 0.7:
            del b[i : i + rng.randint(1, 64)]
        elif op < 0.85:
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        else:
            b = b[:i]
        if not b:
            break
    return bytes(b)


def _fuzz(tmp_path, good_state: dict, seed: int, cases: int) -> dict:
    rng, nprng = random.Random(seed), np.random.default_rng(seed)
    ref = runtime.Session(SizesOnly())
    ref.load_state_dict(good_state)
    ref.save(tmp_path / "good.npz")
    data = (tmp_path / "good.npz").read_bytes()
    target = stepped_session(frames=2, seed=1)
    before = target.state_dict()
    outcomes = {"refused": 0, "loaded": 0}
    for case in range(cases):
        from_file = case % 2 == 1
        path = tmp_path / "fuzz.npz"
        if from_file:
            path.write_bytes(_mutate_file(rng, data))
        else:
            mutated = _mutate_array(rng, nprng, good_state)
        try:
            if from_file:
                target.load(path)
            else:
                target.load_state_dict(mutated)
        except runtime.InputError as exc:
            assert not from_file or exc.file == str(tmp_path / "fuzz.npz"), str(exc)
            assert same_state(target.state_dict(), before), f"case {case}: a refused load changed the Session"
            outcomes["refused"] += 1
            continue
        except Exception as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case} (seed {seed}): {type(exc).__name__} escaped the loader: {exc}")
        # Accepted: a file whose arrays are intact (zip CRC), or a harmless edit of a dict.
        if from_file:
            assert same_state(target.state_dict(), good_state), f"case {case}: a damaged file loaded other arrays"
        outcomes["loaded"] += 1
        target.load_state_dict(before)
    return outcomes


def test_fuzzed_states_give_input_error_and_leave_the_session_unchanged(tmp_path, good_state):
    outcomes = _fuzz(tmp_path, good_state, seed=13, cases=250)
    assert outcomes["refused"] >= 150, outcomes


@pytest.mark.slow
def test_fuzzed_states_many_seeds(tmp_path, good_state):
    for seed in range(8):
        _fuzz(tmp_path, good_state, seed=2000 + seed, cases=500)


def _duplicate_id(a):
    carried = np.flatnonzero(a >= 0)
    a[carried[1]] = a[carried[0]]
    return a


@pytest.mark.parametrize(
    "key, fn, words",
    [
        ("bank.cached_feature", _set((3, 17), np.nan), "expected finite values"),
        ("bank.cached_anchor", lambda a: np.full_like(a, np.nan), "expected finite values"),
        ("bank.confidence", _set(0, np.inf), "expected finite values"),
        ("bank.instance_id", _duplicate_id, "expected unique carried ids"),
        ("bank.next_id", lambda a: np.array(2**63 - 1, np.int64), "expected an int in 0.."),
        ("format", lambda a: np.array(["sparse4d-edge-session"] * 2), "got shape (2,)"),
    ],
)
def test_every_reproducer_in_a_saved_file_names_the_file_and_the_key(tmp_path, good_state, key, fn, words):
    np.savez(tmp_path / "bad.npz", **_edit(good_state, key, fn))
    _refused_file(tmp_path / "bad.npz", key, words)


class FewerAnchors(SizesOnly):
    num_anchor, num_temp_instances = 100, 50


def test_the_bank_argument_keeps_its_policy_and_takes_the_engines_sizes():
    bank = runtime.InstanceBankConfig(tracking="official", confidence_decay=0.5, max_time_interval=1.5)
    config = runtime.Session(FewerAnchors(), bank=bank).bank.config
    assert (config.tracking, config.confidence_decay, config.max_time_interval) == ("official", 0.5, 1.5)
    assert (config.num_anchor, config.num_temp_instances, config.num_output) == (100, 50, 100)
    assert runtime.Session(FewerAnchors()).bank.config.tracking == "paper"


def test_a_bank_size_other_than_the_engines_is_an_input_error():
    bank = runtime.InstanceBankConfig(num_anchor=400, num_temp_instances=50)
    with pytest.raises(
        runtime.InputError, match=r"^bank\.num_anchor: expected the engine's 100 \(or the default\), got 400$"
    ):
        runtime.Session(FewerAnchors(), bank=bank)
    with pytest.raises(TypeError, match="bank: expected a runtime.InstanceBankConfig, got dict"):
        runtime.Session(FewerAnchors(), bank={"tracking": "official"})
