"""Stage II: recombination (eq. 6-9), motion recovery through the projections, and the tiny
text-to-video model end to end (smoothness, cancel, resume, seeds)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from doodle4d.core.config.settings import FWHM_PER_SIGMA, Schedule
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import motion_cameras
from doodle4d.core.guidance.video import VideoSDSettings, VideoSDSGuidance
from doodle4d.core.guidance.video_targets import VideoTargetGuidance
from doodle4d.core.optim.loop import CancelToken, ProgressReport
from doodle4d.core.optim.stage2 import (
    MotionField,
    Stage2Settings,
    axis_angle_matrix,
    recombine,
    run_stage2,
    smoothness_loss,
)
from doodle4d.core.render.raster import RasterSettings, render


def test_recombination_is_eq_6_to_9():
    """Front plane (x, z), side plane (y, z): Δx from the front, Δy from the side, Δz averaged."""
    gen = torch.Generator().manual_seed(0)
    front = torch.randn(5, 16, 4, 2, generator=gen, dtype=torch.float64)
    side = torch.randn(5, 16, 4, 2, generator=gen, dtype=torch.float64)
    out = recombine(front, side)
    assert out.shape == (5, 16, 4, 3)
    assert torch.equal(out[..., 0], front[..., 0])
    assert torch.equal(out[..., 1], side[..., 0])
    assert torch.equal(out[..., 2], (front[..., 1] + side[..., 1]) / 2)
    # The paper's flat indexing: v[2(4i + j)] and v[2(4i + j) + 1] of the flattened views.
    v_front, v_side = front.reshape(5, -1), side.reshape(5, -1)
    i, j = 7, 2
    assert out[3, i, j, 0] == v_front[3, 2 * (4 * i + j)]
    assert out[3, i, j, 1] == v_side[3, 2 * (4 * i + j)]
    assert out[3, i, j, 2] == (v_front[3, 2 * (4 * i + j) + 1] + v_side[3, 2 * (4 * i + j) + 1]) / 2


def test_rotation_and_field_start_at_rest():
    r = axis_angle_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))[0]
    assert torch.allclose(r @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    assert torch.allclose(axis_angle_matrix(torch.zeros(1, 3))[0], torch.eye(3))
    static = torch.rand(3, 4, 3)
    field = MotionField(static, Stage2Settings())
    assert torch.allclose(field.frames(24), static.expand(24, -1, -1, -1))  # Δp = 0 at the start


def test_smoothness_and_alpha():
    still = torch.ones(6, 2, 4, 3)
    assert float(smoothness_loss(still)) == 0
    ramp = torch.arange(6.0).view(6, 1, 1, 1).expand(6, 2, 4, 3)
    assert float(smoothness_loss(ramp)) == 5 * 2 * 4 * 3  # five unit steps per coordinate
    assert float(smoothness_loss(ramp, loop=True)) == (5 + 25) * 2 * 4 * 3
    alpha = Stage2Settings().alpha  # α(s) = 1 − exp(−5 s)
    assert 0 < alpha(0.01) < alpha(0.5) < alpha(1.0) < 1
    assert abs(alpha(0.5) - (1 - math.exp(-2.5))) < 1e-12


def sketch(n: int = 8, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    start = (torch.rand(n, 3, generator=gen) * 2 - 1) * 0.25
    steps = torch.randn(n, 3, 3, generator=gen) * 0.06
    return torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1)  # (N, 4, 3)


@pytest.mark.parametrize(
    "axis, angle",
    [((0.0, 0.0, 1.0), math.pi / 2), ((1.0, 0.0, 0.0), math.pi)],
    ids=["turn-90-about-vertical", "flip-180-about-horizontal"],
)
@pytest.mark.slow
def test_motion_recovery_through_front_and_side_videos(axis, angle):
    """A known 3D motion, seen only as front and side videos, is recovered in 3D."""
    frames, size = 24, 64
    static = sketch()
    centre = static.reshape(-1, 3).mean(0)
    rotation = axis_angle_matrix(torch.linspace(0, angle, frames)[:, None] * torch.tensor(axis))
    truth = torch.einsum("kij,npj->knpi", rotation, static - centre) + centre  # (K, N, 4, 3)
    # 400 iterations: mean error 0.18 % (turn) and 0.15 % (flip) of the sketch's size, 0.28 % and
    # 0.35 % after 1000 (the local ramp starts later there); the bounds are 3 % and 5 %.
    settings = Stage2Settings(
        iterations=400,
        lr=1e-3,  # 3e-3 lands the orthographic flip's last frames in a wrong minimum (7 % error)
        num_frames=frames,
        lambda_smooth=0.0,
        local_ramp=Schedule(0.0, 1.0, start_at=0.75),
        camera=replace(Stage2Settings().camera, width=size, height=size),  # orthographic, fitted
        raster=RasterSettings(line_width=8.0 * FWHM_PER_SIGMA / size),  # σ = 8 px: a wide basin
        preview_every=400,
    )
    cameras = motion_cameras(static, settings)
    videos = render(truth, cameras, settings.raster).image.view(2, frames, size, size)
    guidance = VideoTargetGuidance({"front": videos[0], "right": videos[1]}, blur=Schedule(0.1, 0.0))
    result = run_stage2(guidance, static, settings, seed=0)
    extent = float((static.reshape(-1, 3).amax(0) - static.reshape(-1, 3).amin(0)).norm())
    error = (torch.tensor(result.frames) - truth).norm(dim=-1).mean((1, 2)) / extent  # (K,)
    assert float(error.mean()) < 0.03, error
    assert float(error.max()) < 0.05, error


def winged_sketch() -> tuple[torch.Tensor, torch.Tensor]:
    """Six random body strokes and two wings that share their first control point, the hinge:
    (8, 4, 3) control points (the wings last) and the hinge point."""
    gen = torch.Generator().manual_seed(0)
    start = (torch.rand(6, 3, generator=gen) * 2 - 1) * 0.25
    steps = torch.randn(6, 3, 3, generator=gen) * 0.06
    body = torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1)
    hinge = torch.tensor([0.0, 0.0, 0.12])
    right = [[0.0, 0.0, 0.0], [0.12, 0.06, 0.04], [0.25, 0.02, 0.07], [0.36, -0.07, 0.02]]
    left = [[0.0, 0.0, 0.0], [-0.1, -0.05, 0.05], [-0.22, 0.03, 0.05], [-0.33, 0.08, -0.01]]
    wings = hinge + torch.tensor([right, left])
    return torch.cat([body, wings]), hinge


def flapping_turn(
    static: torch.Tensor, hinge: torch.Tensor, frames: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The articulated target: the two wings flap in opposite directions about the shared axis
    through the hinge (+θ and −θ about y, θ = 0.6 sin 2πt: one beat), and the whole sketch turns
    by 45° about a tilted axis through its centre on top. Returns the frames (K, N, 4, 3) and
    the frames of the flap alone (before the turn)."""
    t = torch.linspace(0, 1, frames)
    theta = 0.6 * torch.sin(2 * math.pi * t)
    flapped = static.expand(frames, -1, -1, -1).clone()
    for stroke, sign in ((-2, 1.0), (-1, -1.0)):
        rotation = axis_angle_matrix(sign * theta[:, None] * torch.tensor([0.0, 1.0, 0.0]))
        flapped[:, stroke] = torch.einsum("kij,pj->kpi", rotation, static[stroke] - hinge) + hinge
    axis = torch.tensor([0.0, 0.3, 1.0])
    turn = axis_angle_matrix((math.pi / 4) * t[:, None] * axis / axis.norm())
    centre = static.reshape(-1, 3).mean(0)
    return torch.einsum("kij,knpj->knpi", turn, flapped - centre) + centre, flapped


@pytest.fixture
def one_thread():
    """An optimisation of 1000 steps follows a different path for each thread count (the sums'
    order): one thread makes the recovery the same on every machine (a 2-core CI and a laptop)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_articulated_motion_recovery_through_front_and_side_videos(one_thread):
    """A rigid turn plus two strokes flapping about a shared hinge, seen only as the front and
    side videos of the default (orthographic, fitted) Stage II cameras, is recovered in 3D with a
    mean control-point error under 2 % of the sketch's size, with Stage II's default iterations,
    learning rate, α and local-ramp schedules. The wings, which no rigid motion explains, are
    recovered too. Only what a weight-free target needs is set: no smoothness prior (the target
    fixes the motion; λ_s would pull it off the truth), 64² frames (CPU time; the stroke keeps its
    default width, a fraction of the height) and the coarse-to-fine blur of the rigid test."""
    frames, size = 24, 64
    static, hinge = winged_sketch()
    truth, flapped = flapping_turn(static, hinge, frames)
    defaults = Stage2Settings()
    settings = Stage2Settings(
        num_frames=frames,
        lambda_smooth=0.0,
        camera=replace(defaults.camera, width=size, height=size),
        preview_every=defaults.iterations,
    )
    assert settings.alpha == defaults.alpha and settings.local_ramp == defaults.local_ramp
    assert (settings.iterations, settings.lr) == (defaults.iterations, defaults.lr)
    cameras = motion_cameras(static, settings)
    videos = render(truth, cameras, settings.raster).image.view(2, frames, size, size)
    guidance = VideoTargetGuidance({"front": videos[0], "right": videos[1]}, blur=Schedule(0.1, 0.0))
    result = run_stage2(guidance, static, settings, seed=0)
    extent = float((static.reshape(-1, 3).amax(0) - static.reshape(-1, 3).amin(0)).norm())
    error = (torch.tensor(result.frames) - truth).norm(dim=-1) / extent  # (K, N, 4)
    flap = float((flapped - static)[:, -2:].norm(dim=-1).mean()) / extent  # the wings' own motion
    assert float(error.mean()) < 0.02, error.mean((1, 2))
    assert float(error.mean((1, 2)).max()) < 0.03, error.mean((1, 2))
    assert float(error[:, -2:].mean()) < flap / 3, (float(error[:, -2:].mean()), flap)


ITERATIONS = 6


@pytest.fixture(scope="module")
def video_guidance(tiny_t2v_eps):
    return VideoSDSGuidance(
        VideoSDSettings(model=str(tiny_t2v_eps), resolution=64, device="cpu"),
        "a horse galloping",
    )


def tiny_settings(**changes) -> Stage2Settings:
    base = dict(
        iterations=ITERATIONS,
        lr=1e-2,
        num_frames=8,
        preview_every=2,
        checkpoint_every=3,
        local_ramp=Schedule(0.0, 1.0, start_at=0.0),
        camera=replace(Stage2Settings().camera, width=64, height=64),
    )
    base.update(changes)
    return Stage2Settings(**base)


@pytest.mark.models
def test_end_to_end_with_tiny_video_model(video_guidance):
    static = sketch(6)
    events: list[ProgressReport] = []
    result = run_stage2(video_guidance, static, tiny_settings(), seed=1, progress=events.append)
    assert result.frames.shape == (8, 6, 4, 3) and np.isfinite(result.frames).all()
    assert [e.iteration for e in events] == list(range(1, ITERATIONS + 1))
    assert {"video_sds", "t", "smooth", "alpha"} <= set(events[0].terms)
    assert [e.iteration for e in events if e.control_points is not None] == [2, 4, 6]
    assert events[-1].control_points.shape == (8, 6, 4, 3)
    assert np.abs(result.frames - static.numpy()).max() > 0  # it moved
    doc = result.document(SketchDocument(static.numpy(), prompt="a horse"), "galloping", {}, 8.0)
    assert doc.num_frames == 8 and doc.motion_prompt == "galloping"


@pytest.mark.models
def test_smoothness_term_lowers_frame_to_frame_change(video_guidance):
    static = sketch(6)
    rough = run_stage2(video_guidance, static, tiny_settings(lambda_smooth=0.0), seed=2)
    smooth = run_stage2(video_guidance, static, tiny_settings(lambda_smooth=1e4), seed=2)

    def jitter(frames: np.ndarray) -> float:
        return float(((frames[1:] - frames[:-1]) ** 2).sum())

    assert jitter(smooth.frames) < jitter(rough.frames)


@pytest.mark.models
def test_seeds_cancel_and_resume(video_guidance, tmp_path):
    static = sketch(6)
    full = run_stage2(video_guidance, static, tiny_settings(), seed=3)
    again = run_stage2(video_guidance, static, tiny_settings(), seed=3)
    other = run_stage2(video_guidance, static, tiny_settings(), seed=4)
    assert np.array_equal(full.frames, again.frames)
    assert not np.allclose(full.frames, other.frames)
    token = CancelToken()
    ckpt = tmp_path / "stage2.ckpt"

    def cancel_at_two(event: ProgressReport) -> None:
        if event.iteration == 2:
            token.cancel()

    part = run_stage2(
        video_guidance, static, tiny_settings(), seed=3, progress=cancel_at_two, cancel=token, checkpoint=ckpt
    )
    assert part.cancelled and part.iterations_done == 2 and np.isfinite(part.frames).all()
    resumed = run_stage2(video_guidance, static, tiny_settings(), seed=3, checkpoint=ckpt)
    assert np.array_equal(resumed.frames, full.frames)
    assert not ckpt.exists()


@pytest.mark.parametrize(
    "change, message",
    [({"iterations": 0}, "iterations"), ({"num_frames": 1}, "2 frames"), ({"lr": -1.0}, "learning rate")],
)
def test_bad_settings(change, message):
    guidance = VideoTargetGuidance({"front": torch.ones(8, 8, 8), "right": torch.ones(8, 8, 8)})
    with pytest.raises(Doodle4DError, match=message):
        run_stage2(guidance, sketch(2), tiny_settings(**change))


def test_bad_sketch_is_refused():
    guidance = VideoTargetGuidance({"front": torch.ones(8, 8, 8), "right": torch.ones(8, 8, 8)})
    with pytest.raises(Doodle4DError, match="shape"):
        run_stage2(guidance, np.zeros((2, 3, 3)), tiny_settings())


def test_an_anchored_field_is_at_rest_in_its_first_frame_whatever_it_learnt():
    """``anchor_first``: with both heads' weights random (as after training), the anchored field's
    frame 0 is the static sketch to the bit while its other frames move; the unanchored one's is not."""
    static = sketch(5)
    gen = torch.Generator().manual_seed(0)
    fields = [MotionField(static, Stage2Settings(), anchored=anchored) for anchored in (False, True)]
    with torch.no_grad():
        for parameter in fields[0].parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=gen) * 0.3)
        fields[1].load_state_dict(fields[0].state_dict())
        free, anchored = (f.frames(8) for f in fields)
    assert not torch.allclose(free[0], static, atol=1e-3)
    assert torch.equal(anchored[0], static)
    assert float((anchored[1:] - static).abs().amax()) > 1e-2


@pytest.mark.slow
def test_an_anchored_motion_cannot_drift_away_and_still_follows_the_frames_after_the_first():
    """Target videos in which every frame, the first too, has sunk by 0.1 and the later ones rise
    again (a drift under a jump): unanchored, Stage II sinks frame 0 with them; with
    ``anchor_first`` frame 0 stays at rest and the last frames still rise to the target's height."""
    static = sketch(6)
    k, size = 8, 64
    lift = torch.tensor([0.0, 0.0, 1.0]) * (-0.1 + 0.15 * torch.linspace(0, 1, k))[:, None]  # (K, 3)
    truth = static + lift[:, None, None, :]
    base = tiny_settings(iterations=120, lr=3e-3, lambda_smooth=0.0, local_motion=False, preview_every=120)
    cameras = motion_cameras(static, base)
    target = render(truth, cameras, base.raster).image.view(2, k, size, size)
    heights = {}
    for anchor in (False, True):
        guidance = VideoTargetGuidance({"front": target[0], "right": target[1]}, blur=Schedule(0.1, 0.0))
        frames = torch.as_tensor(
            run_stage2(guidance, static, replace(base, anchor_first=anchor), seed=0).frames
        )
        heights[anchor] = (frames - static)[..., 2].mean((1, 2))  # (K,) the mean lift of each frame
    assert float(heights[False][0]) < -0.05, heights  # the free field followed the drift
    assert float(heights[True][0]) == 0.0, heights
    assert abs(float(heights[True][-1]) - 0.05) < 0.03, heights  # and the anchored one the rise


def test_re_animating_an_existing_motion_leaves_the_field_unanchored():
    """An existing motion whose first frame has moved (``initial``) is fitted as it is, even with
    ``anchor_first``: re-animation starts from the animator's frames, not from rest."""
    static = sketch(4)
    initial = static.expand(8, -1, -1, -1) + torch.tensor([0.0, 0.0, 0.08])
    guidance = VideoTargetGuidance({"front": torch.zeros(8, 64, 64), "right": torch.zeros(8, 64, 64)})
    settings = tiny_settings(iterations=1, lr=1e-6, anchor_first=True, warm_start_iterations=300)
    frames = run_stage2(guidance, static, settings, initial=initial.numpy()).frames
    assert abs(float((frames[0] - static.numpy())[..., 2].mean()) - 0.08) < 0.02
