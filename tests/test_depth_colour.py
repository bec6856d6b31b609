"""Strokes coloured by depth (``Stage2Settings.depth_colour``, the toy video prior's frames): why a
turn's direction needs them, and that Stage II hands them to the video prior and recovers a turn's
sign from them.

In an orthographic line drawing of uniform ink, a sketch that is its own mirror image in depth
gives the same front and side videos turning left as turning right, so no video prior can tell
the two apart from them; coloured by depth, the two differ."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from doodle4d.core.config.settings import FWHM_PER_SIGMA, Schedule
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import motion_cameras
from doodle4d.core.guidance.video_targets import VideoTargetGuidance
from doodle4d.core.optim.stage2 import Stage2Settings, axis_angle_matrix, run_stage2
from doodle4d.core.render.raster import DEPTH_COLOUR_WIDTH, RasterSettings, render, render_depth_colour

SIZE, FRAMES = 64, 8


def mirrored_sketch() -> torch.Tensor:
    """Two random strokes and their mirror images in x, in y and in both: (8, 4, 3), a sketch
    that both Stage II cameras see the same from behind (front: y mirrored; side: x mirrored)."""
    gen = torch.Generator().manual_seed(3)
    start = (torch.rand(2, 1, 3, generator=gen) * 2 - 1) * 0.25
    strokes = start + torch.cat(
        [torch.zeros(2, 1, 3), torch.randn(2, 3, 3, generator=gen).mul(0.08)], 1
    ).cumsum(1)
    flips = [torch.tensor([sx, sy, 1.0]) for sx in (1.0, -1.0) for sy in (1.0, -1.0)]
    return torch.cat([strokes * flip for flip in flips])


def turned(static: torch.Tensor, degrees: float) -> torch.Tensor:
    """(K, N, 4, 3): ``static`` turned steadily about the vertical z axis through its centre, to
    ``degrees`` (counter-clockwise seen from above, a turn to the left, is positive)."""
    angles = torch.linspace(0, math.radians(degrees), FRAMES)[:, None] * torch.tensor([0.0, 0.0, 1.0])
    centre = static.reshape(-1, 3).mean(0)
    return torch.einsum("kij,npj->knpi", axis_angle_matrix(angles), static - centre) + centre


def settings(**changes) -> Stage2Settings:
    return Stage2Settings(
        **{
            "num_frames": FRAMES,
            "camera": replace(Stage2Settings().camera, width=SIZE, height=SIZE),
            "raster": RasterSettings(line_width=3.0 * FWHM_PER_SIGMA / SIZE),
            **changes,
        }
    )


def videos(frames: torch.Tensor, stage2: Stage2Settings, coloured: bool) -> torch.Tensor:
    """The front and side videos Stage II would hand its prior: (2, K, 3, H, W)."""
    cameras = motion_cameras(frames[0], stage2)
    if coloured:
        images = render_depth_colour(frames, cameras, frames[0], stage2.raster)
    else:
        images = render(frames, cameras, stage2.raster).rgb()
    return images.view(2, FRAMES, 3, SIZE, SIZE)


def test_a_turn_and_its_opposite_look_alike_in_ink_but_not_coloured_by_depth():
    static, stage2 = mirrored_sketch(), settings()
    left, right = turned(static, 60.0), turned(static, -60.0)
    ink_left, ink_right = videos(left, stage2, False), videos(right, stage2, False)
    assert float((ink_left - ink_right).abs().max()) < 1e-4  # the same videos, to float rounding
    assert float((1 - ink_left).mean()) > 0.01  # of a sketch that is there
    coloured_left, coloured_right = videos(left, stage2, True), videos(right, stage2, True)
    differ = (coloured_left - coloured_right).abs().amax(2)  # (2, K, H, W)
    assert float(differ[:, 0].max()) < 1e-4  # the first frames are the same sketch
    assert float(differ[:, 1:].mean()) > 0.1 * float((1 - coloured_left[:, 1:]).mean())
    # The near strokes are dark blue, the far ones orange: the colour is the depth.
    blue_minus_red = (coloured_left[:, :, 2] - coloured_left[:, :, 0]).abs()
    assert float(blue_minus_red.max()) > 0.3


def test_depth_colour_draws_strokes_wider_and_in_colour():
    static, stage2 = mirrored_sketch()[::4], settings()  # two strokes, not mirrored: not overlapping
    cameras = motion_cameras(static, stage2)
    plain = render(static, cameras, stage2.raster).rgb()
    coloured = render_depth_colour(static, cameras, static, stage2.raster)
    assert coloured.shape == plain.shape
    assert float((plain[:, 0] - plain[:, 2]).abs().max()) == 0.0  # ink is grey
    assert float((coloured[:, 0] - coloured[:, 2]).abs().max()) > 0.2  # blue near, orange far
    inked = lambda image: float((image.amin(1) < 0.5).float().sum())  # noqa: E731
    assert DEPTH_COLOUR_WIDTH > 1
    assert inked(coloured) > 1.25 * inked(plain)  # strokes DEPTH_COLOUR_WIDTH times as wide


@pytest.mark.slow
@pytest.mark.parametrize("degrees", [60.0, -60.0], ids=["left", "right"])
def test_stage2_recovers_the_turns_sign_from_depth_coloured_videos(degrees):
    """The target videos of a mirror-symmetric sketch turning, coloured by depth: Stage II with
    ``depth_colour`` turns the sketch the target's way (uniform ink could not say which)."""
    static = mirrored_sketch()
    stage2 = settings(
        iterations=150,
        lr=3e-3,
        lambda_smooth=0.0,
        local_motion=False,
        depth_colour=True,
        preview_every=150,
    )
    target = videos(turned(static, degrees), stage2, True)
    guidance = VideoTargetGuidance({"front": target[0], "right": target[1]}, blur=Schedule(0.1, 0.0))
    frames = torch.as_tensor(run_stage2(guidance, static, stage2, seed=0).frames)
    centre = static.reshape(-1, 3).mean(0)
    start, end = (static - centre)[..., :2].reshape(-1, 2), (frames[-1] - centre)[..., :2].reshape(-1, 2)
    turn = math.degrees(
        math.atan2(
            float((start[:, 0] * end[:, 1] - start[:, 1] * end[:, 0]).sum()), float((start * end).sum())
        )
    )
    assert math.copysign(1.0, turn) == math.copysign(1.0, degrees), turn
    assert abs(turn - degrees) < 15.0, turn


def test_depth_colour_with_a_perspective_camera_is_refused_with_a_way_out():
    perspective = replace(Stage2Settings().camera, orthographic=False)
    with pytest.raises(Doodle4DError, match="orthographic"):
        Stage2Settings(depth_colour=True, camera=perspective).validate()
    Stage2Settings(depth_colour=False, camera=perspective).validate()  # uniform ink: any camera
    with pytest.raises(ValueError, match="orthographic"):
        cameras = motion_cameras(
            mirrored_sketch(), settings(camera=replace(perspective, width=SIZE, height=SIZE))
        )
        render_depth_colour(mirrored_sketch(), cameras, mirrored_sketch())


def test_the_toy_video_prior_sets_depth_colour_and_the_real_models_do_not():
    from doodle4d.core.config.requests import build_requests

    _, toy_request = build_requests({"video_model": "toy"}, motion_prompt="a cube turning left")
    _, real_request = build_requests({}, motion_prompt="a cube turning left")
    assert toy_request.stage2.depth_colour is True
    assert real_request.stage2.depth_colour is False
    assert toy_request.stage2.anchor_first is real_request.stage2.anchor_first is False  # measured: off
