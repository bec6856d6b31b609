"""Nothing lost when two things happen at once: one batch at a time on an output folder
(a second is refused in one line naming the holder, or waits with --wait; a holder that was killed
leaves the folder free); an input that lies where the batch writes is refused before anything runs;
--resume compares the contents of what decides a result (an input edited in place, a setting, a
model), not paths, and says what changed; summary.json records the settings a kept result was made
with. Mesh runs (no model) with the real batch, in subprocesses where two run at once."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.helpers import ENV, MESH, batch_in_process, leftovers, said

pytestmark = pytest.mark.blender  # every run writes scene.blend

HOLD = """
import sys, time
from pathlib import Path
from doodle4d.batch.lock import FolderLock
with FolderLock(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(120)
"""


def hold(out: Path) -> subprocess.Popen:
    """Another process holding ``out`` as a batch does."""
    out.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-c", HOLD, str(out)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, env=ENV)
    assert process.stdout.readline().strip() == "held"
    return process


def box(tmp_path: Path, name: str = "cube.obj", size: float = 1.0) -> Path:
    path = tmp_path / name
    trimesh.creation.box(extents=(size, size, size)).export(path)
    return path


def prompts(path: Path, *seeds: int) -> Path:
    path.write_text("".join(json.dumps({"prompt": "", "seed": s}) + "\n" for s in seeds))
    return path


def consistent(folder: Path) -> dict:
    """The folder's done.json and sketch.json tell of the same run; returns done.json."""
    done = json.loads((folder / "done.json").read_text())
    sketch = json.loads((folder / "sketch.json").read_text())
    assert sketch["seed"] == done["seed"], (folder, sketch["seed"], done["seed"])
    for name, size in done["files"].items():
        assert (folder / name).stat().st_size == size, (folder, name)
    return done


# ------------------------------------------------------------------------------ one folder, one batch
def test_a_second_batch_is_refused_in_one_line_naming_the_holder(tmp_path):
    out, mesh = tmp_path / "out", box(tmp_path)
    holder = hold(out)
    try:
        result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, cwd=tmp_path)
    finally:
        holder.kill()
        holder.wait()
    assert result.returncode == 2
    lines = said(result.stderr)
    assert len(lines) == 1 and lines[0].startswith(
        f"doodle4d.batch: error: {out} is in use by another batch (pid "
    )
    assert f"pid {holder.pid} on " in lines[0] and "--wait SECONDS" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == [".doodle4d.lock"]  # the holder's note, nothing of ours


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_a_holder_that_was_killed_leaves_the_folder_to_the_next_batch(tmp_path, how):
    out, mesh = tmp_path / "out", box(tmp_path)
    holder = hold(out)
    os.kill(holder.pid, how)
    holder.wait()
    result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    consistent(out / "cube")
    assert not (out / ".doodle4d.lock").exists() and not leftovers(out)


@pytest.mark.slow
def test_batches_started_together_with_wait_run_one_after_the_other(tmp_path):
    """Same folder names, other seeds, overlapping entries, one with --resume: whichever runs
    second, every folder is one whole run and summary.json is one batch's account."""
    out, mesh = tmp_path / "out", box(tmp_path)
    first = prompts(tmp_path / "a.jsonl", 1, 2)
    second = prompts(tmp_path / "b.jsonl", 2, 3)
    common = ("--mesh", str(mesh), "--out", str(out), *MESH, "--wait", "600")
    runs = [
        subprocess.Popen([sys.executable, "-m", "doodle4d.batch", "--prompts-file", str(first), *common],
                         cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
        subprocess.Popen([sys.executable, "-m", "doodle4d.batch", "--prompts-file", str(second), *common,
                          "--resume"], cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True),
    ]  # fmt: skip
    results = [run.communicate(timeout=900) for run in runs]
    assert [run.returncode for run in runs] == [0, 0], [r[1][-2000:] for r in results]
    folders = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert folders == ["cube", "cube-2", "summary.json"]
    seeds = {name: consistent(out / name)["seed"] for name in ("cube", "cube-2")}
    summary = json.loads((out / "summary.json").read_text())
    assert {p["folder"]: p["seed"] for p in summary["prompts"]} == seeds  # the last batch's own account
    assert not leftovers(out) and not (out / ".doodle4d.lock").exists()


# ------------------------------------------------------------------------- inputs where it writes
@pytest.mark.parametrize("kind", ["document", "init", "mesh", "prompts-file", "summary"])
def test_an_input_where_the_batch_writes_is_refused_and_kept(tmp_path, kind):
    out = tmp_path / "out"
    (out / "a-cat").mkdir(parents=True)
    inside = {
        "document": out / "a-cat" / "sketch.json",
        "init": out / "a-cat" / "sketch.json",
        "mesh": out / "cube" / "cube.obj",
        "prompts-file": out / ".a-cat.partial" / "prompts.txt",
        "summary": out / "summary.json",
    }[kind]
    inside.parent.mkdir(parents=True, exist_ok=True)
    if kind == "mesh":
        trimesh.creation.box().export(inside)
    else:
        inside.write_text(_sketch() if kind in ("document", "init") else "a cat\n")
    before = inside.read_bytes()
    flags = {
        "document": ("--document", str(inside)),
        "init": ("--init", str(inside), "--prompt", "a cat"),
        "mesh": ("--mesh", str(inside), *MESH),
        "prompts-file": ("--prompts-file", str(inside)),
        "summary": ("--prompts-file", str(inside)),
    }[kind]
    result = batch_in_process(*flags, "--out", str(out), cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    line = said(result.stderr)[-1]
    assert line.startswith("doodle4d.batch: error: --"), line
    assert " lies inside " in line or "this batch writes" in line, line
    assert inside.read_bytes() == before


def test_an_input_in_a_folder_the_batch_does_not_write_is_read(tmp_path):
    out, mesh = tmp_path / "out", box(tmp_path)
    keep = out / "inputs" / "cube.obj"
    keep.parent.mkdir(parents=True)
    keep.write_bytes(mesh.read_bytes())
    result = batch_in_process("--mesh", str(keep), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert keep.read_bytes() == mesh.read_bytes() and consistent(out / "cube")


@pytest.mark.parametrize("where", ["out", "out/inputs"])
def test_a_mesh_in_the_output_folder_itself_or_another_folder_of_it_is_read_and_kept(tmp_path, where):
    out, mesh = tmp_path / "out", box(tmp_path)
    keep = tmp_path / where / "cube.obj"
    keep.parent.mkdir(parents=True)
    keep.write_bytes(mesh.read_bytes())
    result = batch_in_process("--mesh", str(keep), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert keep.read_bytes() == mesh.read_bytes() and consistent(out / "cube")


# ------------------------------------------------------------------------- a model is an input too
def fake_model(folder: Path) -> Path:
    """A model folder's files (what the batch must leave as they are; it is never loaded here)."""
    (folder / "unet").mkdir(parents=True)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"weights")
    (folder / "model_index.json").write_text('{"_class_name": "StableDiffusionPipeline"}')
    return folder


def tree(root: Path) -> dict:
    return {
        str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))
    }


MODEL_CASES = {  # flag, where the model is, --out (relative to tmp_path)
    "--out is the image model folder": ("--image-model", "sd", "sd"),
    "--out inside the image model folder": ("--image-model", "sd", "sd/unet"),
    "--out deep inside the image model folder": ("--image-model", "sd", "sd/unet/new/out"),
    "--out inside the video model folder": ("--video-model", "t2v", "t2v/out"),
    "--out is the tiny encoder folder": ("--tiny-encoder-model", "taesd", "taesd"),
    "--out is a link to the image model folder": ("--image-model", "sd", "link-to-sd"),
    "an image model folder in a prompt's folder": ("--image-model", "out/unet/sd", "out"),
    "an image model file in a prompt's folder": ("--image-model", "out/unet/sd.safetensors", "out"),
    "a model folder in a hidden folder of out": ("--image-model", "out/.cache/sd", "out"),
    "a video model folder in a prompt's folder": ("--video-model", "out/unet/t2v", "out"),
}


@pytest.mark.parametrize("case", list(MODEL_CASES))
def test_a_local_model_where_the_batch_writes_is_refused_and_kept(tmp_path, case):
    flag, model_at, out_at = MODEL_CASES[case]
    model = tmp_path / model_at
    if model.suffix:
        model.parent.mkdir(parents=True)
        model.write_bytes(b"weights")
    else:
        fake_model(model)
    (tmp_path / "link-to-sd").symlink_to(tmp_path / "sd", target_is_directory=True)
    before = tree(tmp_path)
    out = tmp_path / out_at
    args = ("--prompt", "unet", flag, str(model), "--out", str(out), "--iters", "1", "--size", "64")
    result = batch_in_process(*args, cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    (line,) = result.stderr.splitlines()  # one line, before anything ran
    assert line.startswith("doodle4d.batch: error: --"), line
    assert flag in line and ("the batch would write into" in line or "which this batch replaces" in line), (
        line
    )
    assert tree(tmp_path) == before  # not a file of the model moved, written or made


def test_a_model_in_a_folder_of_out_the_batch_does_not_write_passes_the_check(tmp_path):
    from doodle4d.batch.inputs import overwritten_model

    model = fake_model(tmp_path / "out" / "models" / "sd")
    models = {
        "image-model": str(model),
        "video-model": "ali-vilab/text-to-video-ms-1.7b",
    }  # a hub id: no path
    assert overwritten_model(models, tmp_path / "out", ["unet"]) is None
    assert overwritten_model(models, tmp_path / "out", ["models"]) is not None


def _sketch() -> str:
    from doodle4d.core.document.sketch import SketchDocument

    strokes = [[[x, 0, 0], [x, 0.1, 0], [x, 0.1, 0.1], [x, 0.2, 0.1]] for x in (0.0, 0.1, 0.2, 0.3)]
    return SketchDocument(np.asarray(strokes, dtype=float), prompt="a cat").to_json()


# ---------------------------------------------------------------------- resume compares contents
def resumed_line(result) -> str:
    lines = [line for line in said(result.stderr) if line.startswith("doodle4d.batch: cube:")]
    return lines[0]


@pytest.mark.slow
def test_resume_redoes_a_prompt_whose_inputs_or_settings_changed_and_says_what(tmp_path):
    out, mesh = tmp_path / "out", box(tmp_path)
    args = ("--mesh", str(mesh), "--out", str(out), "--resume", *MESH)
    assert batch_in_process(*args, cwd=tmp_path).returncode == 0
    again = batch_in_process(*args, cwd=tmp_path)
    assert resumed_line(again) == "doodle4d.batch: cube: already done, skipped (--resume)"
    summary = json.loads((out / "summary.json").read_text())
    kept = summary["prompts"][0]["made_with"]
    assert kept["generate"]["mesh_sketch"]["iterations"] == 10  # what the kept result was made with

    time.sleep(0.01)
    trimesh.creation.box(extents=(1.0, 2.0, 1.0)).export(mesh)  # the same path, edited in place
    edited = batch_in_process(*args, cwd=tmp_path)
    assert resumed_line(edited) == (
        "doodle4d.batch: cube: not done (what decides it changed: the --mesh file's content); "
        "running it again"
    )
    longer = batch_in_process(*args[:-len(MESH)], "--mesh-strokes", "4", "--mesh-iters", "12", "--size", "64",
                              cwd=tmp_path)  # fmt: skip
    line = resumed_line(longer)
    assert line.startswith("doodle4d.batch: cube: not done (what decides it changed: the settings (") and (
        "mesh_sketch.iterations 10 → 12" in line
    ), line
    assert consistent(out / "cube")["fingerprint"]["settings"]["generate"]["mesh_sketch"]["iterations"] == 12


@pytest.mark.models
@pytest.mark.slow
def test_resume_redoes_a_prompt_whose_model_weight_was_replaced_with_its_size_and_time(tmp_path, tiny_sd_eps):
    model = tmp_path / "sd"
    shutil.copytree(tiny_sd_eps, model)
    out = str(tmp_path / "out")
    args = ("--prompt", "a cat", "--image-model", str(model), "--no-motion", "--out", out, "--resume",
            "--strokes", "4", "--iters", "2", "--size", "64", "--sds-resolution", "64")  # fmt: skip
    assert batch_in_process(*args, cwd=tmp_path).returncode == 0
    weight = next((model / "unet").glob("*.safetensors"))
    info = weight.stat()
    data = bytearray(weight.read_bytes())
    data[-1] ^= 1  # another weight of the same size (the safetensors header is at the start)
    weight.write_bytes(bytes(data))
    os.utime(weight, ns=(info.st_atime_ns, info.st_mtime_ns))  # its time kept, as cp -p and rsync -a do
    again = batch_in_process(*args, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert said(again.stderr)[0] == (
        "doodle4d.batch: a-cat: not done (what decides it changed: the model image.model); running it again"
    )
