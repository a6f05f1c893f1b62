"""sparse4d-run --ray (runtime.apps.fleet): a Ray pool over the scenes of a synthetic dataset.

The reference is the single-process `sparse4d-run` over the same dataset and model; every Ray
run here must reproduce its merged submissions byte for byte. The Ray runs go to one small
cluster of three 1-CPU nodes on this machine (ray.cluster_utils.Cluster), started once for the
module. The dataset is tiny (8 scenes x 2 keyframes, 90x160 JPEGs) and the model is the
session's 64x192 export.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.apps import fleet
from runtime.apps.scenes import DETECTION_FILE, TRACKING_FILE, finished_scenes, read_scene_result
from runtime.backends import Mode
from runtime.instance_bank import InstanceBankConfig
from runtime.manifest import sha256_of

SCENES, FRAMES = 8, 2
OUTPUTS = (DETECTION_FILE, TRACKING_FILE)
REPO = Path(__file__).resolve().parents[1]


def run_cli(*args) -> tuple[int, str]:
    """sparse4d-run in a subprocess -> (exit code, stderr)."""
    p = subprocess.run(
        [sys.executable, "-m", "runtime.apps.run", *map(str, args)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    return p.returncode, p.stderr


def scene_files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "scenes").glob("*.json"))}


def summary_of(out: Path) -> dict:
    return json.loads((out / fleet.SUMMARY_FILE).read_text())


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    from runtime.sim.dataset import write_dataset

    root = tmp_path_factory.mktemp("fleet") / "syn"
    write_dataset(root, scenes=SCENES, frames_per_scene=FRAMES, seed=0, image_size=(90, 160), progress=False)
    return root


@pytest.fixture(scope="module")
def fake_model_dir(tmp_path_factory) -> Path:
    """A folder with a manifest only: enough for the checks that come before the model is read."""
    d = tmp_path_factory.mktemp("fake_model")
    (d / "manifest.json").write_text(json.dumps({"format": "sparse4d-edge-model", "files": {"x.onnx": "0" * 64}}))
    return d


@pytest.fixture(scope="module")
def reference(small_model_dir, dataset_dir, tmp_path_factory) -> Path:
    """The single-process run (no Ray import) over the dataset: the expected bytes."""
    out = tmp_path_factory.mktemp("fleet_ref")
    rc, err = run_cli("--data", dataset_dir, "--model", small_model_dir, "--out", out, "--threads", "1", "--no-bar")
    assert rc == 0, err
    assert "ray" not in err.lower()
    return out


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Three 1-CPU Ray nodes on this machine; the test process is connected as the driver.

    The nodes keep the shipped models in a temporary folder of this test session (the
    environment of the processes the Cluster starts), not in the machine's temp dir.
    """
    ray = pytest.importorskip("ray", reason="the fleet tests need the fleet extra (pip install '.[fleet]')")
    from ray.cluster_utils import Cluster

    store = 400 * 1024 * 1024  # the 64x192 model is ~280 MB; each node holds its copy once
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(fleet.MODEL_CACHE_ENV, str(tmp_path_factory.mktemp("fleet_model_cache")))
        c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": store})
        try:
            for _ in range(2):
                c.add_node(num_cpus=1, object_store_memory=store)
            c.wait_for_nodes()
            ray.init(address=c.address, include_dashboard=False, configure_logging=False)
            yield c
        finally:
            ray.shutdown()
            c.shutdown()


def assert_same_outputs(out: Path, ref: Path, scenes=None) -> None:
    got, want = scene_files(out), scene_files(ref)
    if scenes is not None:
        want = {k: v for k, v in want.items() if k[: -len(".json")] in scenes}
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name] == want[name], f"scenes/{name} differs from the single-process run"
    if scenes is None:
        for name in OUTPUTS:
            assert (out / name).read_bytes() == (ref / name).read_bytes(), f"{name} differs from the single-process run"


# -- bad input: one line, exit 2, before any work -------------------------------------------------


def test_unreachable_address_is_one_line_and_exit_2(dataset_dir, fake_model_dir, tmp_path):
    pytest.importorskip("ray", reason="the address checks run inside the Ray path (pip install '.[fleet]')")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc, err = run_cli(
        "--data", dataset_dir, "--model", fake_model_dir, "--out", tmp_path / "out", "--ray", f"127.0.0.1:{port}"
    )
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"cannot reach a Ray cluster at 127.0.0.1:{port}" in lines[0], err
    assert not (tmp_path / "out" / "scenes").exists()


def test_single_process_path_and_the_fleet_module_do_not_import_ray():
    code = "import sys, runtime.apps.run, runtime.apps.fleet; sys.exit('ray' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO, timeout=120, check=False).returncode == 0


def test_ray_flag_without_ray_installed_is_one_line_and_exit_2(dataset_dir, fake_model_dir, tmp_path):
    code = (
        "import sys; sys.modules['ray'] = None; from runtime.apps import run; "
        f"sys.exit(run.main(['--data', {str(dataset_dir)!r}, '--model', {str(fake_model_dir)!r}, "
        f"'--out', {str(tmp_path / 'out')!r}, '--ray']))"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == 2
    assert p.stderr.strip() == 'sparse4d-run: error: --ray: Ray is not installed (pip install "sparse4d-edge[fleet]")'


def test_malformed_address_is_refused(dataset_dir, fake_model_dir, tmp_path):
    pytest.importorskip("ray", reason="the address checks run inside the Ray path (pip install '.[fleet]')")
    rc, err = run_cli("--data", dataset_dir, "--model", fake_model_dir, "--out", tmp_path / "out", "--ray", "nohost")
    assert rc == 2 and "expected auto, HOST:PORT or ray://HOST:PORT, got 'nohost'" in err


@pytest.mark.slow
def test_model_file_that_does_not_match_its_manifest_is_refused_before_ray_starts(
    small_model_dir, dataset_dir, tmp_path
):
    pytest.importorskip("ray", reason="the check runs inside the Ray path (pip install '.[fleet]')")
    bad = tmp_path / "model"
    shutil.copytree(small_model_dir, bad)
    data = bytearray((bad / "head_first.onnx.data").read_bytes())
    data[1000] ^= 0xFF
    (bad / "head_first.onnx.data").write_bytes(bytes(data))
    rc, err = run_cli("--data", dataset_dir, "--model", bad, "--out", tmp_path / "out", "--ray")
    assert rc == 2
    assert "files['head_first.onnx.data']: SHA-256" in err and "differs from manifest.json's" in err, err
    assert "Started a local Ray instance" not in err


def test_shipped_model_is_checked_against_its_manifest_and_appears_whole(tmp_path):
    import hashlib

    blobs = {"a.onnx": b"graph", "a.onnx.data": b"weights" * 100}
    manifest = json.dumps({"files": {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}}).encode()
    key = hashlib.sha256(manifest).hexdigest()
    files = {"manifest.json": manifest, **blobs}
    corrupt = {**files, "a.onnx.data": b"weights" * 99}
    with pytest.raises(ValueError, match=r"model_dir: a.onnx.data: expected sha256"):
        fleet.materialise_model(key, corrupt.__getitem__, list(files), root=tmp_path)
    assert list(tmp_path.iterdir()) == [], "a failed transfer leaves nothing behind"
    with pytest.raises(ValueError, match=r"manifest.json: expected sha256"):
        fleet.materialise_model("0" * 64, files.__getitem__, list(files), root=tmp_path)
    fetched = []
    folder = fleet.materialise_model(key, lambda n: fetched.append(n) or files[n], list(files), root=tmp_path)
    assert folder == tmp_path / f"model-{key[:16]}"
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == files
    fetched.clear()
    assert fleet.materialise_model(key, lambda n: fetched.append(n) or files[n], list(files), root=tmp_path) == folder
    assert fetched == [], "a node that has the model fetches nothing"
    assert sorted(p.name for p in tmp_path.iterdir()) == [folder.name]


def test_the_summary_counts_in_the_units_of_the_run_and_pluralises_them():
    one = fleet.FleetSummary(
        units_total=1,
        units_skipped=0,
        units_done=1,
        frames_done=1,
        retries=1,
        unit="bag",
        workers=[fleet.WorkerStats(slot=0, units=1, frames=1, busy_s=1.0)],
    )
    head, worker = one.lines()[:2]
    assert head.startswith("[fleet] 1 bag, 1 frame in ") and "over 1 worker x 1 thread); 0 skipped" in head
    assert "1 retry, 0 failed" in head and "worker 0 on ?: 1 bag, 1 frame, busy" in worker
    assert fleet.FleetSummary(units_total=1, units_skipped=1, unit="bag").lines() == [
        "[fleet] the bag was finished by an earlier run"
    ]
    assert fleet.FleetSummary(units_total=2, units_skipped=2).lines() == [
        "[fleet] all 2 scenes were finished by an earlier run; merged them"
    ]
    assert fleet.FleetSummary(units_total=1, units_skipped=1).lines() == [
        "[fleet] the scene was finished by an earlier run; merged it"
    ]


# -- the pool on a three-node cluster -------------------------------------------------------------


@pytest.mark.slow
def test_ray_run_on_three_nodes_equals_single_process_run(cluster, small_model_dir, dataset_dir, reference, tmp_path):
    out = tmp_path / "out"
    rc = fleet.run_on_ray(small_model_dir, dataset_dir, out, address=cluster.address, workers=2, progress=False)
    assert rc == 0
    assert_same_outputs(out, reference)
    s = summary_of(out)
    assert s["units_done"] == SCENES and s["frames_done"] == SCENES * FRAMES and s["failures"] == []
    assert sum(w["frames"] for w in s["workers"]) == SCENES * FRAMES
    assert len({w["node"] for w in s["workers"]}) == 2, "SPREAD should put the two workers on two nodes"
    assert json.loads((out / fleet.FAILURES_FILE).read_text()) == []
    # The workers loaded the model that came through the object store, written into the nodes' cache.
    _, key = fleet.model_files(small_model_dir, check=False)
    shipped = Path(os.environ[fleet.MODEL_CACHE_ENV]) / f"model-{key[:16]}"
    assert (shipped / "manifest.json").read_bytes() == (small_model_dir / "manifest.json").read_bytes()
    # A rerun finds every scene finished: nothing is run and nothing is rewritten.
    before = {p: p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json")}
    assert fleet.run_on_ray(small_model_dir, dataset_dir, out, address=cluster.address, progress=False) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json")} == before
    assert summary_of(out)["units_skipped"] == SCENES and summary_of(out)["units_done"] == 0
    assert_same_outputs(out, reference)


@pytest.mark.slow
def test_workers_run_the_requested_backend_and_precision(cluster, small_model_dir, dataset_dir, tmp_path, capsys):
    """--backend/--precision reach each worker's Engine: a combination the Engine refuses (bf16 on
    onnxruntime) stops the run up front with the Engine's own message, and OUT/run.json records them."""
    out = tmp_path / "out"
    rc = fleet.run_on_ray(
        small_model_dir,
        dataset_dir,
        out,
        address=cluster.address,
        workers=1,
        mode=Mode("onnxruntime", "bf16", None),
        progress=False,
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert "precision: 'bf16' runs on backend 'openvino'" in err and "does not load on node" in err
    recorded = json.loads((out / "run.json").read_text())
    assert recorded["backend"] == "onnxruntime" and recorded["precision"] == "bf16"


class KillAtRandom:
    """The fault injector: SIGKILL a busy worker process at seeded random moments."""

    def __init__(self, seed: int, kills: int, gap_s: tuple[float, float]):
        self.rng, self.left, self.gap_s = random.Random(seed), kills, gap_s
        self.next_t = None
        self.killed: list[tuple[str, int]] = []

    def __call__(self, busy: dict) -> None:
        now = time.monotonic()
        if self.next_t is None:
            self.next_t = now + self.rng.uniform(*self.gap_s)
        if not self.left or not busy or now < self.next_t:
            return
        slot = self.rng.choice(sorted(busy))
        os.kill(busy[slot]["pid"], signal.SIGKILL)
        self.killed.append((busy[slot]["unit"], busy[slot]["pid"]))
        self.left -= 1
        self.next_t = now + self.rng.uniform(*self.gap_s)


@pytest.mark.slow
def test_workers_killed_at_random_moments_still_give_the_single_process_output(
    cluster, small_model_dir, dataset_dir, reference, tmp_path
):
    out = tmp_path / "out"
    chaos = KillAtRandom(seed=10, kills=3, gap_s=(1.0, 4.0))
    rc = fleet.run_on_ray(
        small_model_dir,
        dataset_dir,
        out,
        address=cluster.address,
        workers=3,
        max_retries=3,
        progress=True,
        monitor=chaos,
    )  # the bar also polls the workers' progress
    assert rc == 0
    assert chaos.killed, "the injector never found a busy worker"
    s = summary_of(out)
    assert 1 <= s["retries"] <= len(chaos.killed)
    assert sum(w["restarts"] for w in s["workers"]) == s["retries"]
    assert s["failures"] == [] and s["units_done"] == SCENES
    assert_same_outputs(out, reference)


@pytest.mark.slow
def test_driver_kill_9_then_rerun_equals_an_uninterrupted_run(
    cluster, small_model_dir, dataset_dir, reference, tmp_path
):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "runtime.apps.run",
            "--data",
            str(dataset_dir),
            "--model",
            str(small_model_dir),
            "--out",
            str(out),
            "--ray",
            cluster.address,
            "--workers",
            "2",
            "--no-bar",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 240
        while len(finished_scenes(out)) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the driver ended before it could be killed half-way"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    first = finished_scenes(out)
    assert 3 <= len(first) < SCENES
    for p in (out / "scenes").glob("*.json"):
        read_scene_result(p)  # every scene file the kill left is complete
    assert not (out / DETECTION_FILE).exists()
    rc = fleet.run_on_ray(small_model_dir, dataset_dir, out, address=cluster.address, workers=2, progress=False)
    assert rc == 0
    s = summary_of(out)
    assert s["units_skipped"] == len(first) and s["units_done"] == SCENES - len(first)
    assert not list((out / "scenes").glob(".*")), "a temporary file survived the rerun"
    assert_same_outputs(out, reference)
    merged = json.loads((out / TRACKING_FILE).read_text())["results"]
    assert len(merged) == SCENES * FRAMES


@pytest.mark.slow
def test_scene_with_a_corrupt_image_is_reported_and_the_rest_completes(
    cluster, small_model_dir, dataset_dir, reference, tmp_path
):
    data = tmp_path / "data"
    shutil.copytree(dataset_dir, data)
    from runtime.dataset import NuScenesDataset

    ds = NuScenesDataset(data)
    bad_scene = ds.scenes[3].name
    kf = list(ds.keyframes(bad_scene))[1]
    Path(kf.image_paths[2]).write_bytes(b"this is not a JPEG")
    out = tmp_path / "out"
    logged = []
    rc = fleet.run_on_ray(
        small_model_dir, data, out, address=cluster.address, workers=2, progress=False, log=logged.append
    )
    assert rc == 1
    failures = json.loads((out / fleet.FAILURES_FILE).read_text())
    assert [f["unit"] for f in failures] == [bad_scene]
    assert failures[0]["attempts"] == 1, "a deterministic failure is not retried"
    assert Path(kf.image_paths[2]).name in failures[0]["error"]
    assert any(bad_scene in line and "FAILED" in line for line in logged)
    good = {s.name for s in ds.scenes} - {bad_scene}
    assert finished_scenes(out) == good
    assert_same_outputs(out, reference, scenes=good)


@pytest.mark.slow
def test_worker_that_cannot_see_the_dataset_says_so(cluster, small_model_dir, tmp_path):
    import ray

    from runtime.apps.scenes import SceneSpec

    files, key = fleet.model_files(small_model_dir, check=False)
    refs = {name: ray.put(path.read_bytes()) for name, path in files.items()}
    worker = (
        ray.remote(fleet.UnitWorker)
        .options(num_cpus=1)
        .remote(
            model_key=key,
            model_refs=[refs],
            source=SceneSpec(str(tmp_path / "nowhere"), None, None),
            threads=1,
            bank=InstanceBankConfig(),
        )
    )
    try:
        info = ray.get(worker.ready.remote(), timeout=120)
    finally:
        ray.kill(worker)
    assert info["error"].startswith(f"dataroot: cannot open {tmp_path / 'nowhere'} on node ")


@pytest.mark.slow
def test_model_that_does_not_load_on_the_workers_is_one_line_and_exit_2(
    cluster, small_model_dir, dataset_dir, tmp_path, capsys
):
    import ray

    bad = tmp_path / "model"
    shutil.copytree(small_model_dir, bad)
    (bad / "encoder.onnx").write_bytes(b"not an ONNX graph")  # consistent with its manifest, unloadable
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["files"]["encoder.onnx"] = manifest["graphs"]["encoder"]["sha256"] = sha256_of(bad / "encoder.onnx")
    (bad / "manifest.json").write_text(json.dumps(manifest))
    rc = fleet.run_on_ray(bad, dataset_dir, tmp_path / "out", address=cluster.address, workers=2, progress=False)
    assert rc == 2
    err = [
        ln for ln in capsys.readouterr().err.splitlines() if ln.strip() and not ln.startswith("(")
    ]  # "(pid=..)": Ray's worker logs
    assert len(err) == 1 and err[0].startswith(f"{fleet.PROG}: error: model_dir: does not load on node"), err
    assert not finished_scenes(tmp_path / "out")
    deadline = time.monotonic() + 30  # the pool's actors are gone: every CPU is free again
    while ray.available_resources().get("CPU", 0) < 3 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == 3


@pytest.mark.slow
def test_a_run_begun_in_one_process_is_finished_on_ray(cluster, small_model_dir, dataset_dir, reference, tmp_path):
    out = tmp_path / "out"
    from runtime.dataset import NuScenesDataset

    first = [s.name for s in NuScenesDataset(dataset_dir).scenes[:3]]
    rc, err = run_cli(
        "--data",
        dataset_dir,
        "--model",
        small_model_dir,
        "--out",
        out,
        "--threads",
        "1",
        "--no-bar",
        "--scenes",
        *first,
    )
    assert rc == 0, err
    rc = fleet.run_on_ray(small_model_dir, dataset_dir, out, address=cluster.address, workers=2, progress=False)
    assert rc == 0
    s = summary_of(out)
    assert s["units_skipped"] == 3 and s["units_done"] == SCENES - 3
    assert_same_outputs(out, reference)


# -- resume: only a true match is skipped (issue 29) -----------------------------------------------


@pytest.mark.slow
def test_ray_resume_reruns_changed_or_damaged_scenes_and_skips_only_true_matches(
    cluster, small_model_dir, dataset_dir, reference, tmp_path
):
    """On Ray as in one process: a scene that grew, another image under the same name, a scene file cut
    mid-line and one without its completion record are run again, each with its reason; the rest is
    skipped, and a rerun of an unchanged dataset runs nothing."""
    from resume_data import cut_mid_line, drop_record, truncate_scene
    from runtime.dataset import NuScenesDataset

    data = tmp_path / "data"
    shutil.copytree(dataset_dir, data)  # copy2: the same input as the reference's
    ds = NuScenesDataset(data)
    names = [s.name for s in ds.scenes]
    truncate_scene(ds.table_dir, names[0], keep=1)
    out, logged = tmp_path / "out", []

    def run() -> int:
        logged.clear()
        return fleet.run_on_ray(
            small_model_dir, data, out, address=cluster.address, workers=2, progress=False, log=logged.append
        )

    assert run() == 0
    assert len(read_scene_result(out / "scenes" / f"{names[0]}.json")["samples"]) == 1

    for table in ("scene.json", "sample.json"):  # the whole scene is back
        shutil.copy2(dataset_dir / ds.table_dir.name / table, ds.table_dir / table)
    image = Path(next(ds.keyframes(names[1])).image_paths[0])
    image.write_bytes(Path(next(ds.keyframes(names[4])).image_paths[0]).read_bytes())  # another image, same name
    cut_mid_line(out / "scenes" / f"{names[2]}.json")
    drop_record(out / "scenes" / f"{names[3]}.json")
    assert run() == 0
    s = summary_of(out)
    assert s["units_skipped"] == SCENES - 4 and s["units_done"] == 4 and s["failures"] == []
    text = "\n".join(logged)
    assert f"{names[0]}: changed since its result (frames 1 -> 2, " in text
    assert f"{names[1]}: changed since its result (image files (sizes, modification times) differ), rerun" in text
    assert f"{names[2]}: its result is not readable ({out / 'scenes' / names[2]}.json: " in text
    assert f"{names[3]}: its result {out / 'scenes' / names[3]}.json has no completion record" in text
    assert text.count(", rerun") == 4
    same = {k: v for k, v in scene_files(out).items() if k != f"{names[1]}.json"}
    assert same == {k: v for k, v in scene_files(reference).items() if k != f"{names[1]}.json"}

    before = {p.name: p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json")}
    assert run() == 0
    assert summary_of(out)["units_skipped"] == SCENES and ", rerun" not in "\n".join(logged)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "scenes").glob("*.json")} == before
    assert f"[fleet] all {SCENES} scenes were finished by an earlier run; merged them" in logged


@pytest.mark.slow
def test_ray_resume_of_bags_reruns_changed_or_damaged_ones_and_skips_unchanged_ones(cluster, small_model_dir, tmp_path):
    """Four bags on Ray: one truncated then copied back whole, one replaced by another recording, one whose
    tracks.jsonl is cut mid-line, one whose summary lost its completion record: all four rerun, each
    with its reason; then all four are unchanged and skipped."""
    pytest.importorskip("rosbags", reason="the bag path needs the bags extra (pip install 'sparse4d-edge[bags]')")
    from resume_data import BAG_FRAMES, cut_mid_line, drop_record, resume_bags
    from runtime.apps.bag_runner import BagSet

    made = resume_bags(tmp_path / "made")
    paths = {n: tmp_path / f"{n}.mcap" for n in ("drive", "other", "third", "fourth")}
    paths["drive"].write_bytes(made["cut"])
    for n in ("other", "third", "fourth"):
        shutil.copy(made["full"], paths[n])
    out, logged = tmp_path / "out", []

    def run() -> int:
        logged.clear()
        bags = BagSet(made["rig"], list(paths.values()), single=False)
        return fleet.run_on_ray(
            small_model_dir, None, out, bags=bags, address=cluster.address, workers=2, progress=False, log=logged.append
        )

    def tracks(name: str) -> bytes:
        return (out / name / "tracks.jsonl").read_bytes()

    assert run() == 1  # the truncated bag: its frames before the damage are kept, and it counts as failed
    assert len(tracks("drive").splitlines()) == BAG_FRAMES - 1
    whole = {n: tracks(n) for n in ("third", "fourth")}

    shutil.copy(made["full"], paths["drive"])
    shutil.copy(made["other"], paths["other"])
    cut_mid_line(out / "third" / "tracks.jsonl")
    drop_record(out / "fourth" / "summary.json")
    assert run() == 0
    s = summary_of(out)
    assert s["units_done"] == 4 and s["units_skipped"] == 0 and s["failures"] == [] and s["unit"] == "bag"
    text = "\n".join(logged)
    assert f"{paths['drive']}: changed since its result (size {len(made['cut'])} -> " in text
    assert f"{paths['other']}: changed since its result (" in text
    assert (
        f"{paths['third']}: its result is damaged ({out / 'third' / 'tracks.jsonl'} is not the file its run wrote: "
        in text
    )
    assert f"{paths['fourth']}: its result {out / 'fourth' / 'summary.json'} has no completion record" in text
    assert text.count(", rerun") == 4 and "), skipped" not in text
    assert tracks("drive") == whole["third"] and tracks("other") != whole["third"]
    assert {n: tracks(n) for n in ("third", "fourth")} == whole

    before = {n: (out / n / "tracks.jsonl").stat().st_mtime_ns for n in paths}
    assert run() == 0
    text = "\n".join(logged)
    assert summary_of(out)["units_skipped"] == 4 and text.count("), skipped") == 4 and ", rerun" not in text
    assert {n: (out / n / "tracks.jsonl").stat().st_mtime_ns for n in paths} == before
    assert "[fleet] all 4 bags were finished by an earlier run" in logged
    # the nuScenes submissions of a bag from sparse4d-bag from-nuscenes, as the single-process run writes them
    from runtime.apps import run as run_app

    serial = tmp_path / "serial"
    argv = ["--bag", paths["third"], "--bag-rig", made["rig"], "--model", small_model_dir, "--out", serial, "--no-bar"]
    assert run_app.main([str(a) for a in argv]) == 0
    for name in ("results_nusc.json", "tracking_nusc.json"):
        assert (out / "third" / name).read_bytes() == (serial / name).read_bytes(), name
