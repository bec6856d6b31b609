"""The headless batch under hostile conditions: nothing lost, nothing corrupted, every bad input one
sentence. Real batch runs (mesh runs: no model, no network), real files, a real tmpfs: the batch runs
``batch.main`` in process (scene.blend too: the bpy module in the test's process), and as a subprocess
only where the process itself is what is tested (signals, a clean stdout, an injected fault).

1. a full disk or a bad output folder: nothing half written is marked done, --resume redoes it;
2. any exception in one prompt is that prompt's one line (traceback in OUT/errors.log);
3. prompts that slug alike get their own folders;
4. out-of-range and non-finite option values are refused by argparse, naming the flag;
5. a prompts file is checked whole, each bad line in one sentence;
6. links planted at the partial, final or old folder paths are never followed;
7. SIGINT / SIGTERM stop the batch in one line with no partial folder (and SIGKILL then --resume);
8. stdout stays empty (Blender's "Info: Saved as" is silenced);
9. an --out Blender cannot save under (a backslash, a path past its 1,023 bytes) is refused first.
"""

from __future__ import annotations

import codecs
import io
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
import trimesh

from tests.helpers import (
    BATCH,
    ENV,
    MESH,
    ROOT,
    Running,
    batch_in_process,
    check_outputs,
    leftovers,
    load_batch,
    run_batch,
    said,
)

LONG = ("--mesh-strokes", "4", "--mesh-iters", "300", "--size", "64")  # ~30 s before it plateaus
PAGE = 4096


def pages(size: int) -> int:
    """The bytes a file of ``size`` bytes takes on a tmpfs."""
    return -(-size // PAGE) * PAGE


@pytest.fixture(scope="module")
def finished_cube(tmp_path_factory) -> tuple[Path, Path]:
    """One complete mesh run (its folder and its mesh), copied by the tests that damage a result."""
    base = tmp_path_factory.mktemp("finished")
    mesh = base / "cube.obj"
    trimesh.creation.box().export(mesh)
    result = batch_in_process("--mesh", str(mesh), "--out", str(base / "out"), *MESH, cwd=base)
    assert result.returncode == 0, result.stderr[-3000:]
    return base / "out" / "cube", mesh


@pytest.fixture
def tmpfs(tmp_path):
    """``tmpfs(name, kilobytes, *options)`` mounts a tmpfs at tmp_path/name (skips where mounting is
    not allowed); every mount is unmounted at the end, whatever happened."""
    mounted: list[Path] = []

    def mount(name: str, kilobytes: int, *options: str) -> Path:
        point = tmp_path / name
        point.mkdir()
        opts = ",".join([f"size={kilobytes}k", *options])
        try:
            done = subprocess.run(
                ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)], capture_output=True, text=True
            )
        except FileNotFoundError:
            pytest.skip("no mount command here; the full-disk cases need a tmpfs")
        if done.returncode != 0:
            pytest.skip(f"a tmpfs cannot be mounted here ({done.stderr.strip()}); run the tests as root")
        mounted.append(point)
        return point

    try:
        yield mount
    finally:
        for point in reversed(mounted):
            if subprocess.run(["umount", str(point)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(point)], capture_output=True)


def fill(disk: Path, leave: int) -> int:
    """Fill ``disk`` so that only ``leave`` bytes stay free; returns what is free."""
    free = shutil.disk_usage(disk).free
    assert free > leave, f"the tmpfs has {free} bytes free, fewer than the {leave} to leave"
    (disk / "filler").write_bytes(b"\0" * (free - leave))
    return shutil.disk_usage(disk).free


def mesh_prompts(tmp_path: Path, *seeds: int) -> Path:
    """A prompts file of mesh-only entries (empty prompts) with these seeds."""
    path = tmp_path / "prompts.jsonl"
    path.write_text("".join(json.dumps({"prompt": "", "seed": s}) + "\n" for s in seeds))
    return path


# ----------------------------------------------------------------- 1. full disk, bad output folder
@pytest.mark.blender
def test_a_full_disk_at_scene_blend_marks_nothing_done_and_resume_redoes_it(tmp_path, tmpfs, finished_cube):
    """Blender saves a truncated .blend on a full disk without an error (the batch reads it back)
    or, where the disk fills on a write it checks, says so: either way the prompt fails in one line
    and nothing is marked done; with space again, --resume runs it again."""
    template, mesh = finished_cube
    others = sum(
        pages(p.stat().st_size) for p in template.iterdir() if p.name not in ("scene.blend", "done.json")
    )
    assert (template / "scene.blend").stat().st_size > 40_000  # it cannot fit in what is left
    disk = tmpfs("disk", 2048)
    out = disk / "out"
    out.mkdir()
    fill(disk, others + PAGE + 16_384)  # every file but the .blend fits
    result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Stage I  cube" in result.stderr  # it ran, and failed only at the .blend
    (line,) = said(result.stderr)
    truncated = (
        line.startswith("doodle4d.batch: cube: scene.blend was not written whole (") and "is it full?" in line
    )
    refused = (
        line.startswith("doodle4d.batch: cube: scene.blend cannot be saved: ") and "No space left" in line
    )
    assert truncated or refused, line
    assert "Traceback" not in result.stderr
    assert not (out / "cube").exists() and not list(disk.rglob("done.json")) and not leftovers(out)
    assert not (out / "summary.json").exists()  # nothing finished, nothing summarised

    (disk / "filler").unlink()
    again = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, "--resume", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "Stage I  cube" in again.stderr and "skipped" not in again.stderr  # run again, not skipped
    check_outputs(out / "cube", 4, "")  # whole: every file, the .blend reopened by Blender


@pytest.mark.blender
@pytest.mark.slow
def test_a_disk_full_before_the_images_fails_each_prompt_in_one_line(tmp_path, tmpfs, cube):
    """The writers' own OSError (views.png on a full disk) is each prompt's one line, the batch goes
    on to the next prompt, nothing is marked done, and --resume with space again does both."""
    disk = tmpfs("disk", 2048)
    out = disk / "out"
    fill(disk, 4 * PAGE)  # sketch.json fits, views.png (~47 kB) does not
    prompts = mesh_prompts(tmp_path, 1, 2)
    args = ("--prompts-file", str(prompts), "--mesh", str(cube), "--out", str(out), *MESH)
    result = batch_in_process(*args, cwd=tmp_path)
    assert result.returncode == 1, result.stderr[-3000:]
    lines = said(result.stderr)
    assert [line.split(":")[1].strip() for line in lines] == ["cube", "cube-2"]  # both were tried
    assert all("No space left on device" in line for line in lines), lines
    assert "Traceback" not in result.stderr
    assert not list(disk.rglob("done.json")) and not (out / "cube").exists() and not leftovers(out)

    (disk / "filler").unlink()
    again = batch_in_process(*args, "--resume", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert [p["status"] for p in json.loads((out / "summary.json").read_text())["prompts"]] == ["done"] * 2
    check_outputs(out / "cube", 4, "")
    check_outputs(out / "cube-2", 4, "")


@pytest.mark.parametrize(
    "case, message",
    [
        ("a file", "is a file, not a folder"),
        ("under a file", "cannot make the output folder"),
        ("on a read-only disk", "cannot make the output folder"),
        ("a read-only disk", "cannot write in the output folder"),
        ("a full disk", "cannot write in the output folder"),
    ],
)
def test_a_bad_output_folder_is_refused_before_anything_runs(tmp_path, tmpfs, cube, case, message):
    if case == "a file":
        out = tmp_path / "out.txt"
        out.write_text("not a folder")
    elif case == "under a file":
        (tmp_path / "out.txt").write_text("not a folder")
        out = tmp_path / "out.txt" / "sub"
    elif case == "on a read-only disk":
        out = tmpfs("disk", 64, "ro") / "out"
    elif case == "a read-only disk":
        out = tmpfs("disk", 64, "ro")
    else:
        out = tmpfs("disk", 64)
        fill(out, 0)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 2
    assert said(result.stderr) == result.stderr.splitlines()  # one line, nothing else: no Stage I
    (line,) = said(result.stderr)
    assert line.startswith("doodle4d.batch: error: ") and message in line and str(out) in line
    if "full" in case:
        assert "No space left on device" in line
    if "read-only" in case:
        assert "Read-only file system" in line
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def same_size_and_time(path: Path) -> None:
    """Overwrite ``path`` with other bytes of its size and put its times back, as ``cp -p``,
    ``rsync -a`` and ``tar x`` keep them."""
    info = path.stat()
    path.write_bytes(bytes((b + 1) % 256 for b in path.read_bytes()))
    os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (info.st_size, info.st_mtime_ns)


@pytest.mark.blender
@pytest.mark.parametrize(
    "damage, why",
    [
        ("no marker, a truncated .blend (the old batch's output)", "no done.json: it was not finished"),
        ("the .blend truncated after it was done", "scene.blend has"),
        ("a file listed in done.json deleted", "views.png is missing"),
        ("done.json for another prompt", 'for prompt "a horse", not ""'),
        ("done.json for another seed", "for seed 7, not 0"),
        ("done.json cut short", "not valid JSON"),
        (
            "sketch.json: garbage of its size, its time kept",
            "sketch.json is not the file written",
        ),
        ("views.png: garbage of its size, its time kept", "views.png is not the file written"),
        (
            "scene.blend: garbage of its size, its time kept",
            "scene.blend is not the file written",
        ),
        ("done.json without content hashes (an older batch)", "records no content hash of each file"),
    ],
)
def test_resume_trusts_only_a_matching_done_json(tmp_path, finished_cube, damage, why):
    template, mesh = finished_cube
    out = tmp_path / "out"
    folder = out / "cube"
    shutil.copytree(template, folder)
    marker = json.loads((folder / "done.json").read_text())
    blend = folder / "scene.blend"
    if "truncated" in damage:
        blend.write_bytes(blend.read_bytes()[: blend.stat().st_size // 2])
    if damage.startswith("no marker"):
        (folder / "done.json").unlink()
    elif "deleted" in damage:
        (folder / "views.png").unlink()
    elif "another prompt" in damage:
        (folder / "done.json").write_text(json.dumps({**marker, "prompt": "a horse"}))
    elif "another seed" in damage:
        (folder / "done.json").write_text(json.dumps({**marker, "seed": 7}))
    elif "cut short" in damage:
        (folder / "done.json").write_text(json.dumps(marker)[:40])
    elif "garbage" in damage:
        same_size_and_time(folder / damage.split(":")[0])
    elif "without content hashes" in damage:
        (folder / "done.json").write_text(json.dumps({k: v for k, v in marker.items() if k != "sha256"}))
    result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = said(result.stderr)
    assert lines[0].startswith("doodle4d.batch: cube: not done (") and why in lines[0], lines
    assert lines[0].endswith("; running it again") and lines[1].startswith("doodle4d.batch: cube: wrote ")
    assert "Stage I  cube" in result.stderr
    check_outputs(folder, 4, "")


@pytest.mark.blender
def test_resume_skips_a_complete_folder_without_running(tmp_path, finished_cube):
    template, mesh = finished_cube
    out = tmp_path / "out"
    shutil.copytree(template, out / "cube")
    result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert said(result.stderr) == ["doodle4d.batch: cube: already done, skipped (--resume)"]
    assert "Stage I" not in result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [("cube", "skipped")]


# ------------------------------------------------------------------- 2. any exception, one line
INJECT = """
import sys
from doodle4d import batch
import {module} as target
original, calls = target.{name}, []
def broken(*args, **kwargs):  # a fault no check of the project knows of
    calls.append(1)
    if len(calls) in {failing}:
        raise {error}
    return original(*args, **kwargs)
target.{name} = broken
sys.exit(batch.main(sys.argv[1:]))
"""


def run_with_fault(tmp_path: Path, module: str, name: str, error: str, failing, *args: str):
    """The real batch in a subprocess, with ``module.name`` raising ``error`` on the calls numbered
    in ``failing``."""
    script = tmp_path / "faulty_batch.py"
    fields = {"root": str(ROOT), "batch": str(BATCH), "module": module, "name": name}
    script.write_text(INJECT.format(**fields, error=error, failing=tuple(failing)))
    return subprocess.run(
        [sys.executable, str(script), *args],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=600,
    )


def two_prompts_with_fault(tmp_path: Path, mesh: Path, module: str, name: str, error: str, failing):
    """Two prompts of ``mesh`` (seeds 1 and 2) through :func:`run_with_fault`: the output folder and
    the finished process, which failed (status 1) without a traceback on stderr."""
    out = tmp_path / "out"
    prompts = mesh_prompts(tmp_path, 1, 2)
    args = ("--prompts-file", str(prompts), "--mesh", str(mesh), "--out", str(out), *MESH)
    result = run_with_fault(tmp_path, module, name, error, failing, *args)
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    return out, result


@pytest.mark.blender
def test_an_unexpected_exception_is_one_line_and_the_batch_goes_on(tmp_path, cube):
    out, result = two_prompts_with_fault(
        tmp_path, cube, "doodle4d.core.document.exports", "write_glb", 'RuntimeError("injected fault")', [1]
    )
    lines = said(result.stderr)
    assert (
        lines[0] == f"doodle4d.batch: cube: RuntimeError: injected fault (traceback in {out / 'errors.log'})"
    )
    assert lines[1].startswith("doodle4d.batch: cube-2: wrote ") and len(lines) == 2
    log = (out / "errors.log").read_text()
    assert log.count("Traceback (most recent call last)") == 1 and "RuntimeError: injected fault" in log
    assert "cube (prompt '', seed 1)" in log and "write_outputs" in log
    summary = json.loads((out / "summary.json").read_text())
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [
        ("cube", "failed"),
        ("cube-2", "done"),
    ]
    assert summary["prompts"][0]["error"] == lines[0].removeprefix("doodle4d.batch: cube: ")
    assert not (out / "cube").exists() and not leftovers(out)
    check_outputs(out / "cube-2", 4, "")


@pytest.mark.blender
def test_an_exception_on_the_blender_side_fails_each_prompt_alone(tmp_path, cube):
    """A MemoryError while the .blend is built: every prompt gets its line and its traceback."""
    out, result = two_prompts_with_fault(
        tmp_path, cube, "doodle4d.blender_data.objects", "build_sketch_objects", "MemoryError()", [1, 2]
    )
    log = out / "errors.log"
    assert said(result.stderr) == [
        f"doodle4d.batch: cube: MemoryError (traceback in {log})",
        f"doodle4d.batch: cube-2: MemoryError (traceback in {log})",
    ]
    text = log.read_text()
    assert text.count("Traceback (most recent call last)") == 2 and "save_blend" in text
    assert sorted(p.name for p in out.iterdir()) == ["errors.log"]  # no summary: nothing finished


@pytest.mark.models
def test_a_model_folder_with_a_bad_scheduler_config_fails_each_prompt_in_one_line(tmp_path, tiny_sd_eps):
    """The probe's example: a string where the scheduler config wants a number."""
    model = tmp_path / "model"
    shutil.copytree(tiny_sd_eps, model)
    config = model / "scheduler" / "scheduler_config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "num_train_timesteps": "1000"}))
    (tmp_path / "prompts.txt").write_text("a horse\na cat\n")
    result = batch_in_process(
        "--prompts-file", "prompts.txt", "--image-model", str(model), "--no-motion", "--out", "out",
        "--strokes", "4", "--iters", "2", "--size", "64", "--sds-resolution", "64", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 1
    lines = said(result.stderr)
    assert [line.split(":")[1].strip() for line in lines] == ["a-horse", "a-cat"], lines
    assert "Traceback" not in result.stderr and not (tmp_path / "out" / "a-horse").exists()


# --------------------------------------------------------------------------- 3. unique folders
def test_folder_names_are_unique_and_depend_only_on_the_entries(monkeypatch):
    batch = load_batch(monkeypatch)
    args = batch.parse_args(["--prompt", "a horse"])
    prompts = ["a horse", "A Horse!", "a horse 2", "A HORSE", "", "x" * 70, "X" * 70 + "?"]
    entries = [batch.PromptEntry(p, "", 0) for p in prompts]
    names = batch.folder_names(entries, args)
    long = "x" * 60
    assert names == ["a-horse", "a-horse-2", "a-horse-2-2", "a-horse-3", "sketch-004", long, f"{long}-2"]
    assert batch.folder_names(entries, args) == names  # the same entries, the same folders (--resume)
    mesh_args = batch.parse_args(["--mesh", "cube.obj"])
    assert batch.folder_names(entries[4:5] * 3, mesh_args) == ["cube", "cube-2", "cube-3"]


@pytest.mark.blender
def test_entries_that_slug_alike_get_their_own_folders_and_resume_finds_them(tmp_path, cube):
    out = tmp_path / "out"
    prompts = mesh_prompts(tmp_path, 1, 2)
    args = ("--prompts-file", str(prompts), "--mesh", str(cube), "--out", str(out), *MESH)
    result = run_batch(*args, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout == ""  # 8.: no "Info: Saved as" from Blender
    assert sorted(p.name for p in out.iterdir()) == ["cube", "cube-2", "summary.json"]
    first, second = check_outputs(out / "cube", 4, ""), check_outputs(out / "cube-2", 4, "")
    assert (first.seed, second.seed) == (1, 2)  # the second did not overwrite the first
    summary = json.loads((out / "summary.json").read_text())
    assert [(p["folder"], p["seed"], p["status"]) for p in summary["prompts"]] == [
        ("cube", 1, "done"),
        ("cube-2", 2, "done"),
    ]
    again = batch_in_process(*args, "--resume", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert said(again.stderr) == [
        "doodle4d.batch: cube: already done, skipped (--resume)",
        "doodle4d.batch: cube-2: already done, skipped (--resume)",
    ]


@pytest.mark.blender
@pytest.mark.models
def test_a_horse_and_A_Horse_do_not_share_a_folder(tmp_path, tiny_sd_eps):
    (tmp_path / "prompts.txt").write_text("a horse\nA Horse!\n")
    result = batch_in_process(
        "--prompts-file", "prompts.txt", "--image-model", str(tiny_sd_eps), "--no-motion", "--out", "out",
        "--strokes", "4", "--iters", "2", "--size", "64", "--sds-resolution", "64", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    check_outputs(tmp_path / "out" / "a-horse", 4, "a horse")
    check_outputs(tmp_path / "out" / "a-horse-2", 4, "A Horse!")


# --------------------------------------------------------------------------------- 4. bounds
@pytest.mark.parametrize(
    "args, message",
    [
        (["--strokes", "1025"], "--strokes must be at most 1024, not 1025"),
        (["--frames", "241"], "--frames must be at most 240, not 241"),
        (["--iters", "100001"], "--iters must be at most 100000, not 100001"),
        (["--motion-iters", "1000000"], "--motion-iters must be at most 100000"),
        (["--size", "4097"], "--size must be at most 4096, not 4097"),
        (["--motion-size", "2048"], "--motion-size must be at most 1024, not 2048"),
        (["--sds-resolution", "4"], "--sds-resolution must be at least 8, not 4"),
        (["--seed", str(10**23)], "--seed must be at most 2147483647, not 100000000000000000000000"),
        (["--seed", str(2**31)], "--seed must be at most 2147483647, not 2147483648"),
        (["--seed", "-1"], "--seed must be at least 0, not -1"),
        (["--seed", "9" * 5000], "--seed must be an integer, not '9999"),
        (["--guidance-scale", "nan"], "--guidance-scale must be a finite number, not 'nan'"),
        (["--motion-guidance-scale", "inf"], "--motion-guidance-scale must be a finite number, not 'inf'"),
        (["--stroke-width=-inf"], "--stroke-width must be a finite number, not '-inf'"),
        (["--guidance-scale", "-1"], "--guidance-scale must be at least 0.0, not -1.0"),
        (["--prompt", "x" * 1001], "--prompt: The setting generate.prompt"),
        (["--prompt", "   "], "--prompt is empty"),
    ],
)
def test_out_of_range_options_are_refused_naming_the_flag_and_the_limit(tmp_path, args, message):
    base = [] if "--prompt" in args else ["--prompt", "a horse"]
    result = batch_in_process(*base, *args, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert lines[0].startswith("usage: doodle4d.batch ") and "Traceback" not in result.stderr
    errors = [line for line in lines if line.startswith("doodle4d.batch: error: ")]
    assert errors == [lines[-1]] and message in lines[-1], lines[-1]
    assert len(lines[-1]) < 400  # even for a 5000-digit seed
    assert not (tmp_path / "out").exists()


def test_the_limits_themselves_are_accepted(monkeypatch):
    batch = load_batch(monkeypatch)
    args = batch.parse_args(
        ["--prompt", "a horse", "--strokes", "1024", "--frames", "240", "--iters", "100000",
         "--size", "4096", "--motion-size", "1024", "--seed", str(2**31 - 1)]
    )  # fmt: skip
    generate, animate = batch.requests(batch.read_entries(args)[0], args)
    assert generate["seed"] == animate["seed"] == 2**31 - 1
    assert generate["stage1"]["init"]["num_strokes"] == 1024 and animate["stage2"]["num_frames"] == 240


# ---------------------------------------------------------------------------- 5. prompts file
@pytest.mark.parametrize(
    "lines, message",
    [
        (['{"prompt": null}'], 'Line 1 of prompts.jsonl: "prompt" must be text, not null.'),
        (['{"prompt": 42}'], 'Line 1 of prompts.jsonl: "prompt" must be text, not 42.'),
        (['{"prompt": "a horse", "moton": "x"}'], "unknown key 'moton'; the keys are prompt, motion, seed."),
        (["a cat", '{"motion": "galloping"}'], 'Line 2 of prompts.jsonl has no "prompt"'),
        (['{"prompt": ""}'], 'Line 1 of prompts.jsonl: "prompt" is empty'),
        (['{"prompt": "a horse", "motion": 5}'], '"motion" must be text, not 5.'),
        (['{"prompt": "a horse", "seed": 1e400}'], '"seed" must be an integer, not Infinity.'),
        (['{"prompt": "a horse", "seed": 3.0}'], '"seed" must be an integer, not 3.0.'),
        (['{"prompt": "a horse", "seed": true}'], '"seed" must be an integer, not true.'),
        (['{"prompt": "a horse", "seed": -1}'], '"seed" must be between 0 and 2147483647, not -1.'),
        (['{"prompt": "a horse", "seed": 100000000000000000000000}'], "must be between 0 and 2147483647"),
        (['{"prompt": "a horse", "seed": 1' + "0" * 5000 + "}"], "an integer of more than"),
        (['{"prompt": "a horse", "seed": NaN}'], "holds NaN, which is not a number"),
        (['{"prompt": ' + "[" * 100_000], "nested too deeply"),
        (['{"prompt": "a horse"'], "Line 1 of prompts.jsonl is not valid JSON"),
        (['{"prompt": ["a horse"]}'], 'Line 1 of prompts.jsonl: "prompt" must be text'),
        (['"a horse"', "{}"], 'Line 2 of prompts.jsonl has no "prompt"'),
        (["{1: 2}"], "Line 1 of prompts.jsonl is not valid JSON"),
        (["x" * 100_000], "Line 1 of prompts.jsonl: The setting generate.prompt"),  # 100k characters
        (["[" * 100_000], "Line 1 of prompts.jsonl is nested too deeply"),
        (
            ["a horse", "# fine", "", '{"prompt": "a cat", "seed": 3}', '{"prompt": "x", "seed": "3"}'],
            "Line 5",
        ),
    ],
)
def test_a_bad_prompts_file_is_refused_whole_in_one_line(tmp_path, lines, message):
    (tmp_path / "prompts.jsonl").write_text("\n".join(lines) + "\n")
    result = batch_in_process("--prompts-file", "prompts.jsonl", "--out", "out", cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "Stage I" not in result.stderr
    (line,) = result.stderr.splitlines()  # one line: nothing ran
    assert line.startswith("doodle4d.batch: error: Line ") and message in line, line
    assert len(line) < 400
    assert not (tmp_path / "out").exists()


# JSON that is not a prompt entry is refused, not drawn as text (a line that starts with [ is JSON).
NOT_ENTRIES = [
    ('["a horse"]', "Line 1 of prompts.jsonl is not a prompt entry; write "),
    ('[{"prompt": "a horse", "seed": 3}]', "Line 1 of prompts.jsonl is not a prompt entry"),
    ("[1, 2", "Line 1 of prompts.jsonl is not valid JSON"),
    ("[cinematic] a horse", "Line 1 of prompts.jsonl is not valid JSON"),
    ('\ufeff{"prompt": "a horse",}', "Line 1 of prompts.jsonl is not valid JSON"),  # BOM, then bad JSON
    ("\ufeff{'prompt': 'a horse'}", "Line 1 of prompts.jsonl is not valid JSON"),
    ('\ufeff{"prompt": "a horse", "seed": "3"}', '"seed" must be an integer'),
]


@pytest.mark.parametrize("text, message", NOT_ENTRIES)
def test_json_that_is_not_a_prompt_entry_is_refused_with_a_bom_or_without(tmp_path, text, message):
    (tmp_path / "prompts.jsonl").write_bytes(text.encode("utf-8") + b"\n")
    result = batch_in_process("--prompts-file", "prompts.jsonl", "--out", "out", cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    (line,) = result.stderr.splitlines()
    assert line.startswith("doodle4d.batch: error: ") and message in line, line
    assert not (tmp_path / "out").exists()


ENTRIES = '{"prompt": "a horse", "seed": 3}\n\n# a comment\na cat\n'
ENCODED = {
    "UTF-8 with a BOM (Notepad)": codecs.BOM_UTF8 + ENTRIES.encode("utf-8"),
    "UTF-8 with a BOM, CRLF": codecs.BOM_UTF8 + ENTRIES.replace("\n", "\r\n").encode("utf-8"),
    "UTF-8 with a BOM, a blank first line": codecs.BOM_UTF8 + b"\n  \n" + ENTRIES.encode("utf-8"),
    "UTF-16 LE with a BOM (Notepad's Unicode)": ENTRIES.encode("utf-16"),
    "UTF-16 BE with a BOM": codecs.BOM_UTF16_BE + ENTRIES.encode("utf-16-be"),
    "UTF-32 LE with a BOM": codecs.BOM_UTF32_LE + ENTRIES.encode("utf-32-le"),
    "UTF-32 BE with a BOM": codecs.BOM_UTF32_BE + ENTRIES.encode("utf-32-be"),
    "two files joined, the second with a BOM": b'{"prompt": "a horse", "seed": 3}\n'
    + codecs.BOM_UTF8
    + b"a cat\n",
}


@pytest.mark.parametrize("encoding", list(ENCODED))
def test_a_prompts_file_reads_the_same_whatever_its_byte_order_mark(tmp_path, monkeypatch, encoding):
    batch = load_batch(monkeypatch)
    (tmp_path / "p.jsonl").write_bytes(ENCODED[encoding])
    args = batch.parse_args(["--prompts-file", str(tmp_path / "p.jsonl"), "--seed", "4"])
    entries = [(e.prompt, e.motion, e.seed) for e in batch.read_entries(args)]
    assert entries == [("a horse", "", 3), ("a cat", "", 4)]


def test_a_json_line_ends_at_a_newline_only(tmp_path, monkeypatch):
    batch = load_batch(monkeypatch)  # JSON may hold U+2028 and U+0085 unescaped; str.splitlines cuts there
    text = '{"prompt": "a horse\u2028galloping", "seed": 3}\na cat\u2029in a hat\n'
    (tmp_path / "p.jsonl").write_text(text, encoding="utf-8")
    args = batch.parse_args(["--prompts-file", str(tmp_path / "p.jsonl")])
    assert [(e.prompt, e.seed) for e in batch.read_entries(args)] == [
        ("a horse\u2028galloping", 3),
        ("a cat\u2029in a hat", 0),
    ]
    # U+0085 does not cut its line either: the line is one prompt, refused for its control character
    (tmp_path / "p.jsonl").write_text("a cat\x85in a hat\n", encoding="utf-8")
    with pytest.raises(batch.plan.Refused, match=r"Line 1 .*control character '\\x85' at position 5"):
        batch.read_entries(args)


@pytest.mark.parametrize("codec", ["utf-16-le", "utf-16-be"])
def test_utf16_without_its_byte_order_mark_is_refused_in_one_line(tmp_path, codec):
    (tmp_path / "prompts.jsonl").write_bytes('{"prompt": "a horse"}\na cat\n'.encode(codec))
    result = batch_in_process("--prompts-file", "prompts.jsonl", "--out", "out", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        "doodle4d.batch: error: Line 1 of prompts.jsonl holds a NUL character (UTF-16 without its byte-order "
        "mark?): save the file as UTF-8."
    ]


def test_prompts_file_entries_that_are_fine(tmp_path, monkeypatch):
    batch = load_batch(monkeypatch)
    (tmp_path / "p.jsonl").write_text(
        'a cat\n{"prompt": "a horse", "motion": "galloping", "seed": 2147483647}\n{"prompt": "x"}\n'
    )
    args = batch.parse_args(["--prompts-file", str(tmp_path / "p.jsonl"), "--seed", "4", "--motion", "m"])
    assert [(e.prompt, e.motion, e.seed) for e in batch.read_entries(args)] == [
        ("a cat", "m", 4),
        ("a horse", "galloping", 2**31 - 1),
        ("x", "m", 4),
    ]


def test_an_unreadable_prompts_file_is_one_line(tmp_path):
    (tmp_path / "prompts.jsonl").write_bytes(b'{"prompt": "caf\xe9"}\n')  # not UTF-8
    result = batch_in_process("--prompts-file", "prompts.jsonl", "--out", "out", cwd=tmp_path)
    assert result.returncode == 2
    (line,) = result.stderr.splitlines()
    assert line.startswith("doodle4d.batch: error: cannot read the prompts file prompts.jsonl: ")


# --------------------------------------------------------------------------------------- 6. links
@pytest.mark.blender
@pytest.mark.parametrize("planted", [".cube.partial", ".cube.partial (dangling)", "cube", ".cube.old"])
def test_links_in_the_output_folder_are_never_followed(tmp_path, finished_cube, planted):
    template, mesh = finished_cube
    out, outside = tmp_path / "out", tmp_path / "outside"
    out.mkdir()
    shutil.copytree(template, outside)  # looks complete, done.json and all: still not trusted
    (outside / "keep.txt").write_text("mine")
    before = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in outside.iterdir()}
    target = tmp_path / "nowhere" if "dangling" in planted else outside
    (out / planted.split()[0]).symlink_to(target, target_is_directory=True)
    result = batch_in_process("--mesh", str(mesh), "--out", str(out), *MESH, "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Stage I  cube" in result.stderr  # a link is not a finished folder: it ran
    assert {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in outside.iterdir()} == before
    assert not (tmp_path / "nowhere").exists()
    assert not (out / "cube").is_symlink() and (out / "cube").is_dir()
    assert sorted(p.name for p in out.iterdir()) == ["cube", "summary.json"]  # the link is gone
    check_outputs(out / "cube", 4, "")


# ------------------------------------------------------------------------------------- 7. signals
def children(pid: int) -> list[tuple[int, str]]:
    """The processes whose parent is ``pid``, with their command lines."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        parent = re.search(r"^PPid:\s+(\d+)", status, re.M)
        if parent and int(parent.group(1)) == pid:
            found.append((int(entry.name), command))
    return found


def running(pid: int) -> bool:
    try:
        state = re.search(r"^State:\s+(\S)", Path(f"/proc/{pid}/status").read_text(), re.M).group(1)
    except OSError:
        return False
    return state != "Z"


@pytest.mark.blender
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_stage_one_ends_the_batch_in_one_line(tmp_path, cube, signum):
    out = tmp_path / "out"
    batch = Running("--mesh", str(cube), "--out", str(out), *LONG, cwd=tmp_path)
    batch.wait_for("Stage I  cube")
    assert (out / ".cube.partial").is_dir()  # it is writing
    batch.process.send_signal(signum)
    code = batch.finish()
    assert code == 128 + signum, batch.stderr[-3000:]
    name = signal.Signals(signum).name
    assert said(batch.stderr) == [
        f"doodle4d.batch: interrupted by {name} after 0 of 1 prompts; rerun with --resume to finish"
    ]
    assert "Traceback" not in batch.stderr and "KeyboardInterrupt" not in batch.stderr
    assert not out.exists()  # the batch made it, nothing finished: no partial, no summary, no folder


class CutStream(io.StringIO):
    """stderr that takes a signal (KeyboardInterrupt, as the batch's handler raises it) right after
    its ``cut_at``-th write has gone out."""

    def __init__(self, cut_at: int) -> None:
        super().__init__()
        self.cut_at, self.writes = cut_at, 0

    def write(self, text: str) -> int:
        written = super().write(text)
        self.writes += 1
        if self.writes == self.cut_at:
            raise KeyboardInterrupt
        return written


@pytest.mark.parametrize("cut_at", range(1, 8))  # as tqdm makes a bar, redraws it, closes it
def test_a_signal_that_cuts_a_progress_bar_leaves_the_batchs_next_line_on_its_own(monkeypatch, cut_at):
    """A signal that lands while tqdm draws a bar (its "\r…" with no newline yet) must not glue
    the batch's next line to the bar's: the bar's line is ended when the bars close. Once, a CI run
    lost "interrupted by SIGTERM" that way (the SIGTERM came as the second prompt's bar was made)."""
    from doodle4d.batch.progress import Bars
    from doodle4d.core.worker.protocol import Progress

    stream = CutStream(cut_at)
    monkeypatch.setattr(sys, "stderr", stream)
    bars = Bars("cube-2")
    with pytest.raises(KeyboardInterrupt):
        for stage in ("stage1", "stage2"):  # the second closes the first's bar
            for iteration in range(1, 4):
                bars(Progress(stage, iteration, 20, 0.5))
    try:
        bars.close()  # as run_here's ``finally`` closes them on the way out
    except KeyboardInterrupt:  # the cut came in this close: the batch goes on to say so
        pass
    print("doodle4d.batch: interrupted by SIGTERM after 1 of 3 prompts", file=stream)
    assert stream.writes >= cut_at and "cube-2" in stream.getvalue()
    assert stream.getvalue().splitlines()[-1] == "doodle4d.batch: interrupted by SIGTERM after 1 of 3 prompts"


@pytest.mark.blender
@pytest.mark.slow
def test_sigterm_between_prompts_keeps_what_finished_and_resume_does_the_rest(tmp_path, cube):
    out = tmp_path / "out"
    prompts = mesh_prompts(tmp_path, 1, 2, 3)
    args = ("--prompts-file", str(prompts), "--mesh", str(cube), "--out", str(out))
    batch = Running(*args, "--mesh-strokes", "4", "--mesh-iters", "20", "--size", "64", cwd=tmp_path)
    batch.wait_for("doodle4d.batch: cube: wrote ")
    batch.process.send_signal(signal.SIGTERM)  # while the second prompt runs
    assert batch.finish() == 143, batch.stderr[-3000:]
    lines = said(batch.stderr)
    assert (
        lines[-1]
        == "doodle4d.batch: interrupted by SIGTERM after 1 of 3 prompts; rerun with --resume to finish"
    )
    assert "Traceback" not in batch.stderr
    assert sorted(p.name for p in out.iterdir()) == ["cube", "summary.json"]  # no cube-2, no partial
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] == "SIGTERM"
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [("cube", "done")]
    again = batch_in_process(
        *args, "--mesh-strokes", "4", "--mesh-iters", "20", "--size", "64", "--resume", cwd=tmp_path
    )
    assert again.returncode == 0, again.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [
        ("cube", "skipped"),
        ("cube-2", "done"),
        ("cube-3", "done"),
    ]
    assert not leftovers(out)


@pytest.mark.blender
@pytest.mark.slow
def test_sigterm_in_worker_mode_stops_the_worker_too(tmp_path, cube):
    out = tmp_path / "out"
    batch = Running(
        "--mesh", str(cube), "--out", str(out), *LONG, "--backend-python", sys.executable, cwd=tmp_path
    )
    batch.wait_for("Stage I  cube")
    workers = [pid for pid, command in children(batch.process.pid) if "core.worker" in command]
    assert len(workers) == 1, children(batch.process.pid)
    batch.process.send_signal(signal.SIGTERM)
    assert batch.finish() == 143, batch.stderr[-3000:]
    assert said(batch.stderr) == [
        "doodle4d.batch: interrupted by SIGTERM after 0 of 1 prompts; rerun with --resume to finish"
    ]
    deadline = time.monotonic() + 10
    while running(workers[0]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not running(workers[0]), "the worker outlived the batch"
    assert not out.exists()  # no partial folder, nothing finished


@pytest.mark.blender
def test_resume_after_sigkill_removes_the_stale_partial_folder(tmp_path, cube):
    out = tmp_path / "out"
    batch = Running("--mesh", str(cube), "--out", str(out), *LONG, cwd=tmp_path)
    batch.wait_for("Stage I  cube")
    batch.process.kill()
    assert batch.finish() == -signal.SIGKILL
    assert (out / ".cube.partial").is_dir()  # what a killed batch leaves
    result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, "--resume", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in out.iterdir()) == ["cube", "summary.json"]
    check_outputs(out / "cube", 4, "")


# -------------------------------------------------------------- 9. paths Blender cannot use
def deep(base: Path, total_bytes: int, unit: str = "d") -> Path:
    """A folder under ``base`` whose absolute path is ``total_bytes`` bytes (parts of ≤ 200 bytes)."""
    path = str(base)
    while len(os.fsencode(path)) < total_bytes:
        room = total_bytes - len(os.fsencode(path)) - 1
        part = unit * max(1, min(200, room) // len(unit.encode()))
        path = os.path.join(path, part if room > 0 else "")
    return Path(path)


BLENDER_OUTS = {
    "a backslash in --out": lambda tmp: tmp / "renders\\today",
    "a 4,000-character --out": lambda tmp: deep(tmp, 4000),
    "an --out past the system's own limit": lambda tmp: deep(tmp, 5000),
    "an --out of 1,000 bytes in 500 characters": lambda tmp: deep(tmp, 1000, "é"),
    "an --out that leaves no room for the prompt's files": lambda tmp: deep(tmp, 990),
}


@pytest.mark.parametrize("case", list(BLENDER_OUTS))
def test_an_out_blender_cannot_save_under_is_refused_before_anything_runs(tmp_path, cube, case):
    out = BLENDER_OUTS[case](tmp_path)
    result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    (line,) = result.stderr.splitlines()  # one line, before anything ran: no Stage I
    assert line.startswith("doodle4d.batch: error: --out ") and len(line) < 400, line
    reason = "holds a backslash" if "backslash" in case else "is too long for Blender"
    assert reason in line and line.endswith("--out without one." if "backslash" in case else "shorter --out.")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cube.obj"]  # no folder made


def test_a_backslash_in_the_working_folder_counts_for_a_relative_out(tmp_path, cube):
    here = tmp_path / "shots\\monday"
    here.mkdir()
    result = batch_in_process("--mesh", str(cube), "--out", "out", *MESH, cwd=here)
    assert result.returncode == 2
    assert "holds a backslash" in result.stderr and not (here / "out").exists()


def test_the_longest_path_blender_takes_is_allowed_and_one_byte_more_is_not(tmp_path):
    from doodle4d.batch.blend import BLENDER_PATH_BYTES, LONGEST_NAME, path_problem

    name = "a-horse-galloping-through-the-snow"
    room = BLENDER_PATH_BYTES - len(f"/.{name}.partial/") - LONGEST_NAME
    at_limit = deep(tmp_path, room)
    assert len(os.fsencode(str(at_limit / f".{name}.partial" / ("x" * LONGEST_NAME)))) == BLENDER_PATH_BYTES
    assert path_problem(at_limit, ["cube", name]) is None
    assert "1,024 bytes" in path_problem(Path(str(at_limit) + "x"), ["cube", name])


@pytest.mark.blender
@pytest.mark.slow
def test_a_batch_at_the_longest_out_blender_takes_writes_every_file(tmp_path, cube):
    from doodle4d.batch.blend import BLENDER_PATH_BYTES, LONGEST_NAME

    out = deep(tmp_path, BLENDER_PATH_BYTES - len("/.cube.partial/") - LONGEST_NAME)
    result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    check_outputs(out / "cube", 4, "")
