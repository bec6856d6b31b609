"""Settings and requests are declared once (core/settings.py): the panel, the operators and the
batch take their defaults, descriptions and bounds from the dataclasses, and the module imports
nothing but the standard library, so Blender's own Python can build requests."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import asdict

import pytest

from doodle4d import batch
from doodle4d.core.config.fields import from_dict, to_dict
from doodle4d.core.config.requests import (
    OPTIONS,
    AnimateRequest,
    GenerateRequest,
    Stage2Settings,
    build_requests,
    default_of,
)
from doodle4d.core.config.settings import Schedule
from doodle4d.core.errors import Doodle4DError
from tests.helpers import ROOT, run_blender_script

KEYWORDS = {  # the operators' keyword arguments for each option: operator → property
    "strokes": {"generate": "strokes", "sketch_mesh": "strokes"},
    "iterations": {"generate": "iterations", "sketch_mesh": "iterations"},
    "motion_iterations": {"animate": "iterations"},
    "frames": {"animate": "frames"},
    "seed": {"generate": "seed", "animate": "seed", "sketch_mesh": "seed"},
    "guidance_scale": {"generate": "guidance_scale", "sketch_mesh": "guidance_scale"},
    "image_model": {"generate": "image_model", "sketch_mesh": "image_model"},
    "video_model": {"animate": "video_model"},
    "size": {"generate": "size", "sketch_mesh": "size"},
    "sds_resolution": {"generate": "sds_resolution", "sketch_mesh": "sds_resolution"},
    "motion_size": {"animate": "size"},
    "device": {"generate": "device", "animate": "device", "sketch_mesh": "device"},
    "mesh_strokes": {"sketch_mesh": "mesh_strokes"},
    "mesh_iterations": {"sketch_mesh": "mesh_iterations"},
}


def test_the_batch_takes_every_default_from_the_dataclasses():
    args = batch.parse_args(["--prompt", "a horse"])
    help_text = " ".join(subprocess.run(
        [sys.executable, str(ROOT / "doodle4d_addon" / "batch" / "__main__.py"), "--help"],
        capture_output=True,
        text=True,
    ).stdout.split())  # fmt: skip
    for option in OPTIONS:
        assert getattr(args, option.name) == option.default, option.name
        assert option.cli in help_text, option.cli
        if not isinstance(option.default, bool):
            shown = help_text.replace("- ", "-")
            assert f"(default: {option.default})" in shown or f"(default: {option.default}," in shown, (
                option.name
            )
            if "max" in option.meta:
                assert f"at most {option.meta['max']})" in shown, option.name


def test_the_paper_defaults_are_declared_once():
    """The values the README and the paper give, read from the one place they live."""
    assert default_of("generate.stage1.init.num_strokes") == 16
    assert default_of("generate.stage1.iterations") == 4000
    assert default_of("generate.image.guidance_scale") == 7.5
    assert default_of("animate.video.guidance_scale") == 30.0
    assert default_of("animate.stage2.iterations") == 1000
    assert default_of("generate.image.t_max") == Schedule(0.8, 0.6)


def test_requests_from_options_equal_the_dataclass_defaults():
    generate, animate = build_requests({})
    assert generate == GenerateRequest() and animate == AnimateRequest()
    values = {"strokes": 8, "size": 128, "frames": 4, "seed": 3, "precision": "bf16"}
    generate, animate = build_requests(values, prompt="a cat", motion_prompt="a cat jumping")
    assert generate.stage1.init.num_strokes == 8
    assert (generate.stage1.camera.width, generate.stage1.camera.height) == (128, 128)
    assert animate.stage2.num_frames == 4 and generate.seed == animate.seed == 3
    assert generate.precision == animate.precision == "bf16" and animate.motion_prompt == "a cat jumping"
    with pytest.raises(Doodle4DError, match="Unknown option 'strokez'"):
        build_requests({"strokez": 3})
    with pytest.raises(Doodle4DError, match="num_frames .* must be at least 2, not 1"):
        build_requests({"frames": 1})


def test_requests_round_trip_through_json():
    generate, animate = build_requests({"strokes": 5}, prompt="a horse", motion_prompt="galloping")
    for request in (generate, animate):
        text = json.dumps(to_dict(request))
        assert from_dict(type(request), json.loads(text)) == request
    with pytest.raises(Doodle4DError, match="Unknown setting 'image_model'"):
        from_dict(GenerateRequest, {"image_model": "x"})  # the old flat key: nested now


@pytest.mark.parametrize(
    "schedule, points",
    [
        (Schedule(0.8, 0.6), {0.0: 0.8, 0.5: 0.7, 1.0: 0.6}),
        (Schedule(0.0, 1.0, start_at=0.5), {0.25: 0.0, 0.5: 0.0, 0.75: 0.5, 1.0: 1.0}),
        (Schedule(0.0, 1.0, start_at=1.0), {0.5: 0.0, 1.0: 0.0}),
        (Stage2Settings().alpha, {0.0: 0.0, 0.2: 1 - math.exp(-1.0), 1.0: 1 - math.exp(-5.0)}),
    ],
)
def test_schedules_are_values(schedule: Schedule, points: dict[float, float]):
    for fraction, value in points.items():
        assert abs(schedule(fraction) - value) < 1e-9, (fraction, schedule(fraction), value)
    assert asdict(from_dict(Schedule, to_dict(schedule))) == asdict(schedule)


@pytest.mark.blender
def test_the_panel_and_operators_take_every_default_from_the_dataclasses(
    tmp_path, blender_python, extension_zip
):
    expected = {}
    for option in OPTIONS:
        want = {"default": option.default, "doc": option.doc, "keywords": KEYWORDS.get(option.name, {})}
        want.update({key: option.meta[key] for key in ("min", "max", "soft_max") if key in option.meta})
        expected[option.name] = want
    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "user"), "PATH": "/usr/bin:/bin"}
    run_blender_script(
        blender_python, ROOT / "tests" / "blender_scripts" / "settings_defaults.py", extension_zip,
        json.dumps(expected), env=env, timeout=300,
    )  # fmt: skip


@pytest.mark.blender
def test_the_panel_with_the_toy_models_takes_the_toy_defaults_it_was_not_given(
    tmp_path, blender_python, extension_zip
):
    """Video Model set to toy in the panel, the rest at their defaults: Animate's request has the
    toy priors' frames, size, iterations and guidance, as the batch's has for flags not given; the
    panel values the artist changed and the keywords a caller set are kept."""
    from doodle4d.core.config.toy_settings import IMAGE_DEFAULTS, VIDEO_DEFAULTS

    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "user"), "PATH": "/usr/bin:/bin"}
    run_blender_script(
        blender_python, ROOT / "tests" / "blender_scripts" / "toy_panel_defaults.py", extension_zip,
        json.dumps({**IMAGE_DEFAULTS, **VIDEO_DEFAULTS}), env=env, timeout=300,
    )  # fmt: skip
