"""The toy priors (core.config.toy_settings, core.models.toy): the model name ``toy``, the
defaults it brings, the shipped folders loaded through the one loader, the training script's
quick mode, and the proof that on them the prompt decides the sketch and the motion
(bench/prompt_following.py's short checks)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from doodle4d.core.config import toy_settings
from doodle4d.core.config.estimate import estimate
from doodle4d.core.config.requests import OPTION, build_requests
from doodle4d.core.models import toy
from tests.helpers import ENV, ROOT, batch_in_process


def test_toy_names_the_shipped_folders_in_any_case():
    assert (
        toy_settings.is_toy("toy")
        and toy_settings.is_toy(" Toy ")
        and not toy_settings.is_toy("toy/model")
        and not toy_settings.is_toy(None)
    )
    assert toy.resolve("TOY", "image") == str(toy.FOLDER / "image")
    assert toy.resolve("some/model", "video") == "some/model"
    for kind in toy_settings.KINDS:
        folder = toy.folder(kind)
        assert (folder / "model_index.json").is_file() and (folder / "unet" / "config.json").is_file()
    world = toy.world()
    assert len(world["objects"]) == 10 and [m["name"] for m in world["motions"]] == [
        "turning left",
        "turning right",
        "jumping",
        "swaying",
    ]


def test_toy_defaults_fill_only_what_the_user_did_not_set():
    given = {"image_model", "video_model", "iterations"}
    values = {"image_model": "toy", "video_model": "toy", "iterations": 50}
    generate, animate = build_requests(values, prompt="a teapot", given=given)
    assert generate.stage1.iterations == 50  # the user's
    assert generate.image.resolution == toy_settings.IMAGE_DEFAULTS["sds_resolution"]
    assert (
        generate.stage1.camera.width == generate.stage1.camera.height == toy_settings.IMAGE_DEFAULTS["size"]
    )
    assert (
        animate.stage2.num_frames == toy_settings.VIDEO_DEFAULTS["frames"] and animate.video.resolution == 64
    )
    assert "iterations=50" not in generate.toy_defaults and "sds_resolution=64" in generate.toy_defaults
    assert "frames=8" in animate.toy_defaults
    # Every option in values counts as set when `given` is not said (the panel: the preset sets them).
    generate, animate = build_requests(
        {name: OPTION[name].default for name in ("size", "frames")}
        | {"image_model": "toy", "video_model": "toy"}
    )
    assert (
        generate.stage1.camera.width == OPTION["size"].default
        and animate.stage2.num_frames == OPTION["frames"].default
    )
    # The real models' defaults stay as they are.
    generate, animate = build_requests({}, prompt="a teapot")
    assert (
        generate.toy_defaults == () == animate.toy_defaults
        and generate.image.resolution == OPTION["sds_resolution"].default
    )


def test_only_the_toy_model_brings_its_defaults():
    generate, animate = build_requests({"image_model": "toy"}, prompt="a cube", given={"image_model"})
    assert (
        generate.toy_defaults
        and animate.toy_defaults == ()
        and animate.stage2.num_frames == OPTION["frames"].default
    )


@pytest.mark.parametrize(
    "motion, negative",
    [
        ("a suzanne turning left", "a suzanne turning right"),
        ("a teapot turning right", "a teapot turning left"),
        ("  Turning Left ", "turning right"),  # any case, spaces around
        # both turns: the swapped prompt would name both again and oppose the prompt
        ("a cube turning left and turning right", ""),
        ("a teapot jumping", ""),  # no opposite in the toy world: no negative prompt
        ("a teapot swaying", ""),
        ("a teapot turning leftwards", ""),  # whole words only
    ],
)
def test_a_toy_turn_gets_the_opposite_turn_as_its_negative_prompt(motion: str, negative: str):
    assert toy_settings.opposite_motion(motion) == negative
    _, animate = build_requests({"video_model": "toy"}, motion_prompt=motion, given={"video_model"})
    assert animate.video.negative_prompt == negative
    assert (f"motion_negative_prompt={negative}" in animate.toy_defaults) == bool(negative)
    # In the panel every option counts as given: an empty negative prompt still takes the toy's.
    _, animate = build_requests({"video_model": "toy", "motion_negative_prompt": ""}, motion_prompt=motion)
    assert animate.video.negative_prompt == negative


def test_a_negative_prompt_of_ones_own_is_kept_and_the_real_model_gets_none():
    values = {"video_model": "toy", "motion_negative_prompt": "a teapot jumping"}
    _, animate = build_requests(values, motion_prompt="a teapot turning left")
    assert animate.video.negative_prompt == "a teapot jumping"
    assert not any(item.startswith("motion_negative_prompt") for item in animate.toy_defaults)
    _, animate = build_requests({}, motion_prompt="a teapot turning left")  # ModelScope: as set
    assert animate.video.negative_prompt == "" and animate.toy_defaults == ()
    generate, animate = build_requests(
        {"negative_prompt": "blurry", "motion_negative_prompt": "static"}, prompt="a cat"
    )
    assert generate.image.negative_prompt == "blurry" and animate.video.negative_prompt == "static"
    line = toy.announcement(
        {"video_model": "toy"}, [("frames", 8), ("motion_negative_prompt", "a teapot turning right")]
    )
    assert line.endswith('set for them: frames 8, motion_negative_prompt "a teapot turning right"'), line


def test_no_estimate_is_made_for_the_toy_priors():
    generate, animate = build_requests(
        {"image_model": "toy", "video_model": "toy"}, prompt="a cube", given=set()
    )
    assert estimate(generate, device="cpu") is None and estimate(animate, device="cpu") is None
    generate, _ = build_requests({}, prompt="a cube")
    assert estimate(generate, device="cpu") is not None


def test_the_batch_knows_which_flags_were_given():
    from doodle4d.batch.cli import parse_args

    args = parse_args(
        ["--prompt", "a cube", "--image-model", "toy", "--iters", str(OPTION["iterations"].default)]
    )
    assert args.given_options == {"image_model", "iterations"}  # a flag at its default value counts


@pytest.mark.models
def test_the_shipped_priors_load_through_the_one_loader():
    import torch
    from diffusers import UNet2DConditionModel, UNet3DConditionModel

    from doodle4d.core.guidance.sd_loading import load_sd_components
    from doodle4d.core.guidance.video import load_video_components

    image = load_sd_components("toy", torch.device("cpu"), torch.float32)
    video = load_video_components("Toy", torch.device("cpu"), torch.float32)
    assert isinstance(image.unet, UNet2DConditionModel) and isinstance(video.unet, UNet3DConditionModel)
    assert image.vae.config.scaling_factor == video.vae.config.scaling_factor == 0.18215  # SD's scale
    ids = image.tokenizer("A front view of a teapot").input_ids
    assert len(ids) == 8, ids  # bos, six words each one token, eos: the closed world's words are whole
    total = sum(p.stat().st_size for p in toy.FOLDER.rglob("*") if p.is_file())
    assert total <= 40 * 2**20, total


@pytest.mark.models
@pytest.mark.slow
def test_the_training_script_quick_mode_runs_from_scratch(tmp_path):
    out = tmp_path / "toy"
    done = subprocess.run(
        [sys.executable, "-m", "bench.train_toy", "--quick", "--out", str(out)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    stages = {json.loads(line)["stage"] for line in done.stdout.splitlines() if line.startswith("{")}
    assert {"vae", "image", "video-vae", "video", "recognizer", "done"} <= stages
    for kind in toy_settings.KINDS:
        assert (out / kind / "unet" / "diffusion_pytorch_model.safetensors").is_file()
    assert (out / "training.png").stat().st_size > 1000 and json.loads((out / "toy.json").read_text())[
        "objects"
    ]


@pytest.mark.models
@pytest.mark.slow
def test_the_video_prior_tells_a_left_turn_from_a_right_one():
    """The shipped video prior alone, no optimisation: a cube's and a cylinder's clips turning left
    and turning right (sketches it never saw, painted by depth as Stage II paints them for it;
    shapes made here, so a fresh clone needs no ../shared) denoise better under their own turn's
    caption than under the opposite one. (On uniform ink no prior could: a cube turning left draws
    what it draws turning right.)"""
    from bench.prompt_following import motion_losses

    rows = motion_losses(["cube", "cylinder"], 1, draws=16, motions=["turning left", "turning right"])
    assert len(rows) == 4
    for row in rows:
        assert row["ok"], row  # its own turn's caption has the lower loss


@pytest.mark.models
@pytest.mark.slow
def test_the_prompt_decides_the_sketch():
    """Two objects through Stage I from random strokes, on the shipped priors: the recogniser names
    each in most of its views, and the view recogniser the teapot's front and back as such.
    bench/prompt_following.py --breaks shows which broken methods this and the motion's check
    catch."""
    from bench.prompt_following import short_checks

    results = short_checks()
    assert results["passed"], results


@pytest.mark.models
@pytest.mark.slow
def test_the_prompt_decides_the_motion():
    """One sketch (the mesh path's teapot, tests/data/teapot_sketch.json) through Stage II under
    "jumping" and under "turning left", on the shipped priors at the toy defaults: the first lifts
    it more than it turns it, more than twice as high as the second, and by 0.15 to 1.5 sketch
    radii (the clips jump half a radius); the second turns it left by 45° or more (half the
    clips' 90°); in both every frame's scale stays within 0.85–1.15. `bench/prompt_following.py
    --breaks` shows it fails with the global part frozen."""
    from bench.prompt_following import short_motion_checks

    results = short_motion_checks()
    assert results["passed"], results


@pytest.mark.blender
@pytest.mark.models
@pytest.mark.slow
def test_a_batch_on_the_toy_priors_says_so_and_records_it(tmp_path):
    out = tmp_path / "out"
    done = batch_in_process(
        "--prompt",
        "a cube",
        "--motion",
        "a cube turning left",
        "--image-model",
        "toy",
        "--video-model",
        "toy",
        "--iters",
        "20",
        "--motion-iters",
        "5",
        "--out",
        str(out),
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if "toy image and video priors" in line]
    assert len(lines) == 1 and "set for them: size 128" in lines[0] and "iterations 20" not in lines[0], lines
    assert lines[0].endswith('perp_neg 1.0, motion_negative_prompt "a cube turning right"'), lines
    document = json.loads((out / "a-cube" / "sketch.json").read_text())
    assert document["settings"]["image"]["model"] == "toy"
    assert "sds_resolution=64" in document["settings"]["toy_defaults"]
    assert "frames=8" in document["settings"]["motion"]["toy_defaults"]
    assert "motion_negative_prompt=a cube turning right" in document["settings"]["motion"]["toy_defaults"]
    summary = json.loads((out / "summary.json").read_text())
    assert str(toy.folder("video")) in summary["settings"]["toy_priors"]
    assert (out / "a-cube" / "scene.blend").is_file()
