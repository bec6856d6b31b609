"""The batch on a Ray cluster (``doodle4d.batch --ray``, doodle4d_addon/batch/cluster.py): a real local
Ray cluster that this module starts (``ray.init(num_cpus=2)``) and shuts down, the batch run as a
real subprocess that joins it by address (as a driver joins a cluster made with ``ray start
--head``), real tiny models, real files, a worker process really killed.

1. three prompts as Ray tasks write the files the local batch writes, byte for byte but the .blend;
   each worker loads its models once;
2. --resume over a half-done Ray batch runs only what is missing;
3. a killed worker's prompt runs again and completes; a broken model fails only its prompt;
4. Ctrl-C leaves only complete folders (and stops the Ray the batch started);
5. a Blender without ray (``blender -c doodle4d --ray``) drives the cluster through its backend;
6. a driver without bpy has the workers build scene.blend.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from doodle4d.batch.cluster import ClusterSettings
from tests.helpers import (
    BATCH,
    BPY45,
    ENV,
    MESH,
    RAY_NICENESS,
    ROOT,
    Running,
    check_outputs,
    leftovers,
    load_batch,
    run_batch,
    run_blender_script,
    said,
)

TINY = ("--strokes", "6", "--iters", "3", "--size", "64", "--sds-resolution", "64",
        "--motion-iters", "2", "--frames", "5", "--motion-size", "64")  # fmt: skip
THREE = "a horse\na cat\na dog\n"
# One local Ray cluster for the module: under pytest-xdist all its tests run in the same worker.
pytestmark = pytest.mark.xdist_group("ray-cluster")
# Made by the batch, so not byte for byte alike between two runs: the .blend files name the folder
# they were saved in, and done.json holds the seconds and their sizes.
BLENDER_FILES = {"scene.blend", "scene.abc", "done.json"}
RETRIES = ClusterSettings().retries


@pytest.fixture(scope="module")
def ray_address():
    """A local Ray cluster of 2 CPUs and a small object store, for this module's batches to join."""
    ray = pytest.importorskip(
        "ray", reason="no ray in this Python: run `bash .ci/setup.sh` (the cluster extra)"
    )
    sigterm = signal.getsignal(signal.SIGTERM)  # ray.init takes SIGTERM over; pytest's comes back
    saved = {name: os.environ.get(name) for name in ("HF_HUB_OFFLINE", *RAY_NICENESS)}
    os.environ["HF_HUB_OFFLINE"] = "1"  # the workers inherit it: no hub look-ups for local folders
    os.environ.update(RAY_NICENESS)  # the raylet reads it: workers at nice 0 (tests.helpers)
    ray.init(num_cpus=2, object_store_memory=100 * 1024**2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        signal.signal(signal.SIGTERM, sigterm)
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def ray_said(stderr: str) -> list[str]:
    """The batch's lines about its prompts and its workers (not the estimate printed before them)."""
    return [
        line
        for line in said(stderr)
        if not line.startswith(("doodle4d.batch: estimate", "doodle4d.batch: warning: "))
    ]


def folders(out: Path) -> dict[str, set[str]]:
    return {p.name: {f.name for f in p.iterdir()} for p in out.iterdir() if p.is_dir()}


def summary_of(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def worker_processes() -> dict[int, str]:
    """The Ray worker processes of the batch's actors, by pid, with their titles (Ray names a
    worker ``ray::PromptWorker`` and, while it runs a prompt, ``ray::PromptWorker.run``)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                title = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
            except OSError:
                continue
            if title.startswith("ray::PromptWorker"):
                found[int(entry.name)] = title
    return found


def ray_head_processes() -> set[int]:
    """The pids of every Ray head on this machine (its GCS server and raylet)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                command = (entry / "cmdline").read_bytes().split(b"\0")[0].decode()
            except OSError:
                continue
            if re.search(r"(gcs_server|raylet)$", command):
                found.add(int(entry.name))
    return found


@pytest.fixture(scope="module")
def three_prompts(tmp_path_factory, ray_address, tiny_sd_eps, tiny_t2v_eps):
    """The same three prompts with tiny models run by the local batch and on Ray (two workers)."""
    base = tmp_path_factory.mktemp("three")
    (base / "prompts.txt").write_text(THREE)
    models = ("--image-model", str(tiny_sd_eps), "--video-model", str(tiny_t2v_eps))
    args = ("--prompts-file", "prompts.txt", *models, *TINY)
    local = run_batch(*args, "--out", "local", cwd=base)
    assert local.returncode == 0, local.stderr[-3000:]
    on_ray = run_batch(*args, "--out", "ray", "--ray", ray_address, cwd=base)
    assert on_ray.returncode == 0, on_ray.stderr[-3000:]
    return base, args, on_ray


# ------------------------------------------------------------------------- 1. the same files
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.models
def test_three_prompts_on_ray_write_what_the_local_batch_writes(three_prompts):
    base, _, on_ray = three_prompts
    local, out = base / "local", base / "ray"
    assert on_ray.stdout == ""  # Ray's own notes go to stderr too
    assert folders(out) == folders(local) and set(folders(out)) == {"a-horse", "a-cat", "a-dog"}
    for name, files in folders(out).items():
        for file in files - BLENDER_FILES:  # the document, images, SVGs, glTF, USD: byte for byte
            assert (out / name / file).read_bytes() == (local / name / file).read_bytes(), f"{name}/{file}"
        marker, local_marker = (json.loads((d / name / "done.json").read_text()) for d in (out, local))
        for done in (marker, local_marker):
            done.pop("seconds")
            done["files"] = sorted(done["files"])
            done["sha256"] = {file: h for file, h in done["sha256"].items() if file not in BLENDER_FILES}
        assert marker == local_marker
    check_outputs(out / "a-horse", 6, "a horse", frames=5)
    lines = ray_said(on_ray.stderr)
    assert lines[0] == "doodle4d.batch: 3 prompts on 2 Ray workers (one CPU each)"
    assert sorted(line.split(":")[1].strip() for line in lines[1:]) == ["a-cat", "a-dog", "a-horse"]
    prompts = summary_of(out)["prompts"]
    assert [(p["folder"], p["status"], p["attempts"]) for p in prompts] == [
        ("a-horse", "done", 1),
        ("a-cat", "done", 1),
        ("a-dog", "done", 1),
    ]
    # Each worker loaded the image and the video model for its first prompt, and none after.
    by_worker: dict[str, list[int]] = {}
    for p in prompts:
        by_worker.setdefault(p["worker"], []).append(p["models_loaded"])
    assert sorted(by_worker.values()) == [[2], [2, 0]]


# ------------------------------------------------------------------------------- 2. --resume
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.models
def test_resume_over_a_half_done_ray_batch_runs_only_what_is_missing(tmp_path, three_prompts, ray_address):
    base, args, _ = three_prompts
    out = tmp_path / "out"
    shutil.copytree(base / "ray", out)
    shutil.copy(base / "prompts.txt", tmp_path)
    shutil.rmtree(out / "a-cat")
    (out / ".a-cat.partial").mkdir()  # what a killed driver left
    (out / "a-dog" / "done.json").unlink()  # written last: a-dog was not finished
    horse = {p.name: p.stat().st_mtime_ns for p in (out / "a-horse").iterdir()}
    result = run_batch(*args, "--out", str(out), "--ray", ray_address, "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = ray_said(result.stderr)
    assert lines[:3] == [
        "doodle4d.batch: a-horse: already done, skipped (--resume)",
        "doodle4d.batch: a-dog: not done (no done.json: it was not finished); running it again",
        "doodle4d.batch: 2 prompts on 2 Ray workers (one CPU each)",
    ]
    assert sorted(line.split(":")[1].strip() for line in lines[3:]) == ["a-cat", "a-dog"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "a-horse").iterdir()} == horse  # untouched
    assert [(p["folder"], p["status"]) for p in summary_of(out)["prompts"]] == [
        ("a-horse", "skipped"),
        ("a-cat", "done"),
        ("a-dog", "done"),
    ]
    assert folders(out) == folders(base / "ray") and not leftovers(out)
    for name in ("a-cat", "a-dog"):  # the same seed: the same document as the first run's
        assert (out / name / "sketch.json").read_bytes() == (base / "ray" / name / "sketch.json").read_bytes()


# ------------------------------------------------------------------------------------ 3. faults
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.models
def test_a_killed_worker_is_retried_and_a_broken_model_fails_only_its_prompt(
    tmp_path, ray_address, tiny_sd_eps, cube
):
    """One worker, three prompts: its process is killed in the first (a mesh alone), which runs again
    and completes; the second needs the image model, whose folder is broken, and fails in one line,
    never retried; the third runs on."""
    model = tmp_path / "model"
    shutil.copytree(tiny_sd_eps, model)
    config = model / "scheduler" / "scheduler_config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "num_train_timesteps": "1000"}))
    prompts = tmp_path / "prompts.jsonl"
    prompts.write_text('{"prompt": "", "seed": 1}\na horse\n{"prompt": "", "seed": 2}\n')
    out = tmp_path / "out"
    batch = Running(
        "--prompts-file", str(prompts), "--mesh", str(cube), "--image-model", str(model), "--no-motion",
        "--out", str(out), "--mesh-strokes", "4", "--mesh-iters", "100", "--strokes", "4", "--iters", "2",
        "--size", "64", "--sds-resolution", "64", "--ray", ray_address, "--ray-workers", "1", cwd=tmp_path,
    )  # fmt: skip
    batch.wait_for("Stage I  cube: ")  # the worker is in the middle of the first prompt
    (killed,) = [pid for pid, title in worker_processes().items() if title == "ray::PromptWorker.run"]
    os.kill(killed, signal.SIGKILL)
    assert batch.finish(timeout=300) == 1, batch.stderr[-3000:]
    lines = ray_said(batch.stderr)
    assert lines[0] == "doodle4d.batch: 3 prompts on 1 Ray worker (one CPU each)"
    again = rf"running it again \(attempt 2 of {RETRIES + 1}\)"
    died = rf"doodle4d\.batch: cube: its Ray worker died \(\w+Error: .*\); {again}"
    assert re.fullmatch(died, lines[1]), lines[1]
    assert lines[2].startswith("doodle4d.batch: cube: wrote ")
    failed = [line for line in lines if line.startswith("doodle4d.batch: a-horse:")]
    assert failed == [lines[3]] and f"'{model}'" in lines[3], lines  # one line, no retry
    assert lines[4].startswith("doodle4d.batch: cube-2: wrote ") and len(lines) == 5
    assert "Traceback" not in batch.stderr
    prompts = summary_of(out)["prompts"]
    assert [(p["folder"], p["status"], p["attempts"]) for p in prompts] == [
        ("cube", "done", 2),
        ("a-horse", "failed", 1),
        ("cube-2", "done", 1),
    ]
    assert prompts[1]["error"] == lines[3].removeprefix("doodle4d.batch: a-horse: ")
    assert prompts[0]["worker"].rpartition(":")[2] != str(killed)  # it completed on the restarted worker
    assert sorted(folders(out)) == ["cube", "cube-2"] and not leftovers(out)
    check_outputs(out / "cube", 4, "")


# ----------------------------------------------------------------------------------- 4. Ctrl-C
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
def test_interrupting_the_driver_leaves_only_complete_folders(tmp_path, cube):
    """``--ray`` alone: the batch starts a Ray of its own, and Ctrl-C stops it with the workers. One
    worker runs the three prompts in turn, so when the first is written the third cannot finish
    before the signal has acted (it needs two whole prompts' time), whatever the machine's load."""
    heads = ray_head_processes()
    prompts = tmp_path / "prompts.jsonl"
    prompts.write_text("".join(json.dumps({"prompt": "", "seed": s}) + "\n" for s in (1, 2, 3)))
    out = tmp_path / "out"
    batch = Running(
        "--prompts-file", str(prompts), "--mesh", str(cube), "--out", str(out), "--mesh-strokes", "4",
        "--mesh-iters", "150", "--size", "64", "--ray", "--ray-workers", "1", cwd=tmp_path,
    )  # fmt: skip
    batch.wait_for("doodle4d.batch: cube: wrote ")
    batch.process.send_signal(signal.SIGINT)
    assert batch.finish(timeout=120) == 130, batch.stderr[-3000:]
    done = sorted(folders(out))
    assert done in (["cube"], ["cube", "cube-2"]), done
    assert ray_said(batch.stderr)[-1] == (
        f"doodle4d.batch: interrupted by SIGINT after {len(done)} of 3 prompts; rerun with --resume to finish"
    )
    assert "Traceback" not in batch.stderr and not leftovers(out)
    summary = summary_of(out)
    assert summary["interrupted"] == "SIGINT"
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [(name, "done") for name in done]
    for name in done:  # complete: done.json lists every file with its size
        files = json.loads((out / name / "done.json").read_text())["files"]
        assert files == {p.name: p.stat().st_size for p in (out / name).iterdir() if p.name != "done.json"}
    deadline = time.monotonic() + 30
    while ray_head_processes() - heads and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not ray_head_processes() - heads, "the Ray the batch started outlived it"
    assert not worker_processes()


# ------------------------------------------------------------------ 5. Blender without ray
@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
@pytest.mark.skipif(not BPY45.exists(), reason="no Blender 4.5 module (.venv45): run bash .ci/setup.sh")
def test_blender_without_ray_drives_the_cluster_through_its_backend(tmp_path, cube, ray_address):
    """`blender -c doodle4d --ray ADDRESS` in Blender 4.5's Python (no torch, no ray): the extension's
    backend Python relays to the cluster; Blender writes OUT/ and builds the .blend."""
    import build

    archive = build.build(tmp_path / "dist")
    env = dict(ENV, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = ROOT / "tests" / "blender_scripts" / "cli_command.py"
    args = ["--mesh", str(cube), "--out", str(tmp_path / "out"), *MESH, "--ray", ray_address]
    result = run_blender_script(BPY45, script, archive, sys.executable, *args, env=env, timeout=600)
    assert "doodle4d.batch: 1 prompt on 1 Ray worker (one CPU each)" in result.stderr
    assert "Stage I  cube: 10/10" in result.stderr  # no tqdm here: a line per tenth of the stage
    check_outputs(tmp_path / "out" / "cube", 4, "")


@pytest.mark.blender
@pytest.mark.skipif(not BPY45.exists(), reason="no Blender 4.5 module (.venv45): run bash .ci/setup.sh")
def test_a_python_without_ray_and_no_backend_is_refused_in_one_line(tmp_path):
    env = {k: v for k, v in ENV.items() if k != "DOODLE4D_BACKEND_PYTHON"}
    result = subprocess.run(
        [str(BPY45), str(BATCH), "--prompt", "a horse", "--out", "out", "--ray"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2
    (line,) = result.stderr.splitlines()
    assert line.startswith(
        "doodle4d.batch: error: ray is not importable in this Python (a stock Blender has none)"
    )
    assert "--backend-python" in line and not (tmp_path / "out").exists()


# ------------------------------------------------------------------------ 6. a driver without bpy
NO_BLENDER = """
import importlib.abc, runpy, sys
class NoBlender(importlib.abc.MetaPathFinder):  # this driver's Python has no bpy
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {{"bpy", "bpy_extras", "bmesh", "mathutils"}}:
            raise ImportError(f"no {{name}} in this Python")
sys.meta_path.insert(0, NoBlender())
sys.argv = [{batch!r}, *sys.argv[1:]]
runpy.run_path({batch!r}, run_name="__main__")
"""


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.blender
def test_a_driver_without_bpy_has_the_workers_build_the_blend(tmp_path, cube, ray_address):
    script = tmp_path / "no_blender_batch.py"
    script.write_text(NO_BLENDER.format(batch=str(BATCH)))
    out = tmp_path / "out"
    result = subprocess.run(
        [sys.executable, str(script), "--mesh", str(cube), "--out", str(out), *MESH, "--ray", ray_address],
        cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert ray_said(result.stderr)[-1].startswith("doodle4d.batch: cube: wrote ")
    check_outputs(out / "cube", 4, "")


# ------------------------------------------------------------------------------------- flags
def test_ray_flags_take_their_declared_defaults(monkeypatch):
    batch = load_batch(monkeypatch)
    defaults = ClusterSettings()
    args = batch.parse_args(["--prompt", "a horse", "--ray"])
    assert batch.cluster.settings_of(args) == ClusterSettings(address="local")
    assert (args.ray_gpus_per_prompt, args.ray_retries, args.ray_workers) == (
        defaults.gpus_per_prompt,
        defaults.retries,
        defaults.workers,
    )
    args = batch.parse_args(
        ["--prompt", "a", "--ray", "auto", "--gpus-per-prompt", "0.5", "--ray-retries", "0"]
    )
    assert batch.cluster.settings_of(args) == ClusterSettings(address="auto", gpus_per_prompt=0.5, retries=0)
    assert batch.parse_args(["--prompt", "a"]).ray is None


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--ray", "--gpus-per-prompt", "0"], "argument --gpus-per-prompt: must be a positive number, not 0"),
        (
            ["--ray", "--gpus-per-prompt", "inf"],
            "argument --gpus-per-prompt: must be a positive number, not inf",
        ),
        (["--ray", "--ray-retries", "-1"], "argument --ray-retries: must be an integer of 0 or more, not -1"),
        (
            ["--ray", "--ray-workers", "two"],
            "argument --ray-workers: must be an integer of 0 or more, not 'two'",
        ),
        (["--ray-retries", "5"], "--ray-retries is for a Ray batch: add --ray"),
    ],
)
def test_bad_ray_flags_are_refused_in_one_line(monkeypatch, capsys, args, message):
    batch = load_batch(monkeypatch)
    with pytest.raises(SystemExit) as exit_:
        batch.parse_args(["--prompt", "a horse", *args])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"doodle4d.batch: error: {message}"
