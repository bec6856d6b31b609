"""The headless batch entry: files, errors, exit codes. Refusals and runs run ``batch.main`` in
process (scene.blend with the bpy module in the test's process); runs that watch stdout, another
Python or the modules a fresh interpreter imports run it as a real subprocess."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import BATCH, ENV, ROOT, batch_in_process, check_outputs, run_batch, run_blender_script

__all__ = ["BATCH", "ENV", "ROOT", "check_outputs", "run_batch"]  # imported by tests/test_ray_batch.py


@pytest.mark.blender
@pytest.mark.models
def test_batch_with_tiny_models_from_a_prompts_file(tmp_path, tiny_sd_eps, tiny_t2v_eps):
    prompts = tmp_path / "prompts.jsonl"
    prompts.write_text(
        '{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}\n\n# a comment\na cat\n'
    )
    result = batch_in_process(
        "--prompts-file", str(prompts), "--out", str(tmp_path / "out"),
        "--image-model", str(tiny_sd_eps), "--video-model", str(tiny_t2v_eps),
        "--strokes", "6", "--iters", "3", "--size", "64", "--sds-resolution", "64",
        "--motion-iters", "2", "--frames", "5", "--motion-size", "64", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a-cat", "a-horse", "summary.json"]
    horse = check_outputs(tmp_path / "out" / "a-horse", 6, "a horse", frames=5)
    cat = check_outputs(tmp_path / "out" / "a-cat", 6, "a cat", frames=5)
    assert horse.settings["image"]["model"] == str(tiny_sd_eps)
    assert horse.settings["stage1"]["iterations"] == 3
    assert (horse.seed, horse.motion_prompt) == (3, "a horse galloping")
    assert (cat.seed, cat.motion_prompt) == (0, "a cat")
    assert horse.settings["motion"]["stage2"]["num_frames"] == 5
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [
        ("a-horse", "done"),
        ("a-cat", "done"),
    ]
    assert all(p["seconds"] > 0 and p["frames"] == 5 for p in summary["prompts"])
    # --resume skips what is complete and redoes what is missing.
    shutil.rmtree(tmp_path / "out" / "a-cat")
    again = batch_in_process(
        "--prompts-file", str(prompts), "--out", str(tmp_path / "out"), "--resume",
        "--image-model", str(tiny_sd_eps), "--video-model", str(tiny_t2v_eps),
        "--strokes", "6", "--iters", "3", "--size", "64", "--sds-resolution", "64",
        "--motion-iters", "2", "--frames", "5", "--motion-size", "64", cwd=tmp_path,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    assert "a-horse: already done, skipped (--resume)" in again.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [(p["folder"], p["status"]) for p in summary["prompts"]] == [
        ("a-horse", "skipped"),
        ("a-cat", "done"),
    ]
    check_outputs(tmp_path / "out" / "a-cat", 6, "a cat", frames=5)


@pytest.mark.blender
def test_blender_without_torch_runs_the_batch_through_the_worker(tmp_path, blender_python, cube):
    """Blender's own Python has no torch: the batch hands the job to a backend Python."""
    result = run_batch(
        "--mesh", str(cube), "--out", str(tmp_path / "out"), "--mesh-strokes", "12", "--mesh-iters", "4",
        "--size", "64", "--output", "both", "--backend-python", sys.executable, cwd=tmp_path,
        python=blender_python,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Stage I  cube" in result.stderr  # the worker's progress reached the bars
    assert result.stdout == ""  # Blender's "Info: Saved as ..." does not reach stdout
    check_outputs(tmp_path / "out" / "cube", 12, "", objects=("CURVE", "GREASEPENCIL"))


@pytest.mark.blender
@pytest.mark.models
def test_no_motion_gives_a_static_sketch(tmp_path, tiny_sd_eps):
    result = batch_in_process(
        "--prompt", "a horse", "--no-motion", "--out", str(tmp_path / "out"),
        "--image-model", str(tiny_sd_eps), "--strokes", "4", "--iters", "2", "--size", "64",
        "--sds-resolution", "64", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    check_outputs(tmp_path / "out" / "a-horse", 4, "a horse")


def mesh_run(mesh: Path, out: Path, iterations: int) -> list[str]:
    """A batch of one mesh, no model: 12 strokes, ``iterations`` iterations, 64 px views."""
    flags = {"--mesh": mesh, "--out": out, "--mesh-strokes": 12, "--mesh-iters": iterations, "--size": 64}
    return [str(item) for pair in flags.items() for item in pair]


# ``python -m doodle4d.batch ARGS`` that writes, as it exits, which model libraries it imported
REPORT_IMPORTS = """
import runpy, sys
report = sys.argv.pop(1)
try:
    runpy.run_module("doodle4d.batch", run_name="__main__", alter_sys=True)
finally:
    with open(report, "w") as file:
        file.write(" ".join(name for name in ("diffusers", "transformers") if name in sys.modules))
"""


@pytest.mark.blender
def test_batch_with_a_mesh_and_no_model_works_offline(tmp_path, cube):
    """A mesh alone needs no model, and its run imports no model library either (they take
    longer to import than the whole mesh run takes)."""
    report = tmp_path / "imported.txt"
    args = mesh_run(cube, tmp_path / "out", iterations=5)
    command = [sys.executable, "-c", REPORT_IMPORTS, str(report), *args]
    result = subprocess.run(command, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout == ""  # Blender's "Info: Saved as ..." does not reach stdout
    check_outputs(tmp_path / "out" / "cube", 12, "")
    assert report.read_text() == ""


@pytest.mark.blender
def test_the_summary_and_the_document_say_how_many_threads_each_stage_used(tmp_path, cube, monkeypatch):
    import torch

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # a cap the policy keeps to
    before = torch.get_num_threads()
    try:
        result = batch_in_process(*mesh_run(cube, tmp_path / "out", iterations=3), cwd=tmp_path)
        assert result.returncode == 0, result.stderr[-3000:]
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["prompts"][0]["threads"] == {"stage1": 1}
        document = json.loads((tmp_path / "out" / "cube" / "sketch.json").read_text())
        assert document["settings"]["threads_used"]["count"] == 1
        assert document["settings"]["threads_used"]["reason"] == "small work"  # 64 px views, no model
        assert document["settings"]["threads_used"]["counts_used"] == [1]
        again = batch_in_process(*mesh_run(cube, tmp_path / "two", 3), "--threads", "2", cwd=tmp_path)
        assert again.returncode == 0, again.stderr[-3000:]
        used = json.loads((tmp_path / "two" / "cube" / "sketch.json").read_text())["settings"]["threads_used"]
        assert (used["count"], used["reason"], used["setting"]) == (2, "the threads setting", 2)
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--bogus"], "unrecognized arguments"),
        ([], "give --prompt"),
        (["--prompts-file", "missing.txt"], "cannot read the prompts file"),
        (["--prompts-file", "bad.jsonl"], 'Line 2 of bad.jsonl has no "prompt"'),
        (["--prompt", "a horse", "--strokes", "0"], "--strokes must be a positive"),
        (["--prompt", "a horse", "--iters", "-1"], "--iters must be a positive"),
        (["--prompt", "a horse", "--iters", "x"], "--iters must be a positive integer, not 'x'"),
        (["--prompt", "a horse", "--frames", "1"], "--frames must be at least 2"),
        (["--prompt", "a horse", "--frames", "0"], "--frames must be a positive"),
        (["--prompt", "a horse", "--precision", "fp8"], "invalid choice: 'fp8'"),
        (["--mesh", "cube.obj", "--strokes", "12"], "--strokes set a prompt's sketch; for a mesh alone use"),
        (["--mesh", "cube.obj", "--mesh-up", "x"], "invalid choice: 'x'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, message):
    """A bad argument: argparse's usage, then one error line; a bad file it names: the one line."""
    (tmp_path / "bad.jsonl").write_text('a horse\n{"motion": "no prompt"}\n')
    result = batch_in_process(*args, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and message in errors[0]
    assert result.stderr.splitlines()[-1] == errors[0] and errors[0].startswith("doodle4d.batch: error: ")
    assert result.stderr.startswith("usage: doodle4d.batch ") == (args[:1] != ["--prompts-file"])
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_failing_prompt_is_reported_and_nothing_is_written(tmp_path):
    result = batch_in_process(
        "--prompt", "a horse", "--image-model", str(tmp_path / "nowhere.safetensors"),
        "--out", str(tmp_path / "out"), "--iters", "2", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 1
    assert "a-horse: The model file or folder" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.blender
def test_extension_cli_command_runs_the_batch(tmp_path, blender_python, cube, extension_zip):
    """`blender -c doodle4d ARGS`: the handler the extension registers, with the backend Python
    from its preferences. (The Blender binary is not available here; the bpy module is.)"""
    env = dict(ENV, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = ROOT / "tests" / "blender_scripts" / "cli_command.py"
    args = mesh_run(cube, tmp_path / "out", iterations=3)
    run_blender_script(blender_python, script, extension_zip, sys.executable, *args, env=env, timeout=600)
    check_outputs(tmp_path / "out" / "cube", 12, "")


def test_precision_and_low_memory_reach_both_requests(monkeypatch):
    from doodle4d import batch  # importing the package needs no bpy

    args = batch.parse_args(["--prompt", "a horse", "--precision", "bf16", "--low-memory"])
    generate, animate = batch.requests(batch.read_entries(args)[0], args)
    assert generate["precision"] == animate["precision"] == "bf16"
    assert generate["low_memory"] is animate["low_memory"] is True
    args = batch.parse_args(["--prompt", "a horse"])
    generate, animate = batch.requests(batch.read_entries(args)[0], args)
    assert generate["precision"] == animate["precision"] == "auto"
    assert generate["low_memory"] is animate["low_memory"] is False
