"""LiveSketch's clip augmentation (core.augment): exact identity, one warp per clip, known warps,
torchvision's draw ranges, and the guidances and Stage II with it on."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from doodle4d.core.config.settings import AugmentSettings, Schedule
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings
from doodle4d.core.optim.loop import CancelToken, ProgressReport
from doodle4d.core.render.augment import (
    augment,
    crop_matrix,
    draw_crop,
    draw_homography,
    draw_perspective,
    perspective_matrix,
    warp,
)

ON = AugmentSettings(enabled=True)  # LiveSketch's: perspective 0.5 with p = 1, crop 0.4–1, ratio 1


def rand(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


def eye(n: int) -> torch.Tensor:
    return torch.eye(3, dtype=torch.float64).expand(n, 3, 3)


def homographies(n: int, height: int, width: int, settings: AugmentSettings, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.stack([draw_homography(height, width, settings, gen) for _ in range(n)])  # (n, 3, 3)


# --- the identity is exact ------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(3, 3, 17, 23), (2, 4, 3, 17, 23)], ids=["images", "clips"])
def test_the_identity_warp_returns_the_input_and_its_gradient_bit_for_bit(shape):
    weights = rand(*shape, seed=1)

    def loss(x: torch.Tensor) -> torch.Tensor:
        return ((x - 0.3) ** 2 * weights).sum()

    plain = rand(*shape).requires_grad_()
    loss(plain).backward()
    warped_input = rand(*shape).requires_grad_()
    warped = warp(warped_input, eye(shape[0]))
    loss(warped).backward()
    assert torch.equal(warped, warped_input)
    assert torch.equal(warped_input.grad, plain.grad)


def test_no_perspective_and_the_full_crop_draw_exactly_the_identity():
    settings = AugmentSettings(enabled=True, perspective_probability=0.0, crop_scale=(1.0, 1.0))
    assert torch.equal(homographies(5, 32, 32, settings, seed=0), eye(5))
    clips = rand(2, 3, 3, 32, 32)
    assert torch.equal(augment(clips, settings, torch.Generator().manual_seed(0)), clips)


# --- one warp per clip ----------------------------------------------------------------------------


def test_every_frame_of_a_clip_gets_the_clips_warp():
    clips = rand(2, 5, 3, 32, 32)  # (V, K, 3, H, W)
    matrices = homographies(2, 32, 32, ON, seed=3)
    out = warp(clips, matrices)
    for k in range(clips.shape[1]):
        assert torch.equal(out[:, k], warp(clips[:, k], matrices))
    # augment() is those draws, in order, then that warp.
    assert torch.equal(augment(clips, ON, torch.Generator().manual_seed(3)), out)


def test_identical_frames_stay_identical_and_two_clips_get_different_warps():
    frame = rand(1, 1, 3, 32, 32)
    clips = frame.expand(2, 6, 3, 32, 32).contiguous()  # two clips of one repeated frame
    out = augment(clips, ON, torch.Generator().manual_seed(4))
    assert all(torch.equal(out[v, k], out[v, 0]) for v in range(2) for k in range(6))
    assert not torch.equal(out[0, 0], clips[0, 0])
    assert (out[0] - out[1]).abs().max() > 0.1


# --- known warps ----------------------------------------------------------------------------------


def test_an_integer_translation_moves_the_pixels_and_fills_the_rest_white():
    images = rand(2, 3, 12, 16)
    shift = torch.tensor([[1.0, 0.0, 3.0], [0.0, 1.0, -2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    out = warp(images, shift.expand(2, 3, 3))  # out(x, y) = in(x + 3, y − 2)
    assert torch.equal(out[..., 2:, :-3], images[..., :-2, 3:])
    assert (out[..., :2, :] == 1).all() and (out[..., :, -3:] == 1).all()


def test_a_2x_zoom_out_puts_every_other_pixel_in_the_top_left_quadrant():
    images = rand(1, 3, 16, 20)
    zoom = torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64))[None]  # out(x, y) = in(2x, 2y)
    out = warp(images, zoom, fill=0.25)
    assert torch.equal(out[..., :8, :10], images[..., ::2, ::2])
    assert (out[..., 8:, :] == 0.25).all() and (out[..., :, 10:] == 0.25).all()


def test_a_2x_crop_of_a_quadrant_is_a_bilinear_resize_of_it():
    images = rand(2, 3, 16, 20)
    out = warp(images, crop_matrix(0, 0, 8, 10, 16, 20).expand(2, 3, 3))
    resized = F.interpolate(images[..., :8, :10], size=(16, 20), mode="bilinear", align_corners=False)
    # The border rows and columns differ by design: outside the crop there is image (or white),
    # where interpolate repeats the crop's edge.
    torch.testing.assert_close(out[..., 1:-1, 1:-1], resized[..., 1:-1, 1:-1])


def test_a_half_pixel_shift_averages_neighbours_and_blends_with_white_at_the_border():
    images = rand(1, 3, 6, 7)
    half = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)[None]
    out = warp(images, half)
    torch.testing.assert_close(out[..., :-1], (images[..., :-1] + images[..., 1:]) / 2)
    torch.testing.assert_close(out[..., -1], (images[..., -1] + 1) / 2)


def test_the_perspective_matrix_maps_the_moved_corners_onto_the_frame_corners():
    corners = [[0, 0], [63, 0], [63, 47], [0, 47]]
    moved = [[5, 3], [60, 9], [50, 40], [2, 44]]
    m = perspective_matrix(moved, corners)
    for (x, y), (u, v) in zip(moved, corners, strict=True):
        p = m @ torch.tensor([x, y, 1.0], dtype=torch.float64)
        torch.testing.assert_close(p[:2] / p[2], torch.tensor([u, v], dtype=torch.float64))
    assert torch.equal(perspective_matrix(corners, corners), torch.eye(3, dtype=torch.float64))


def test_the_warp_is_differentiable_in_the_images():
    images = rand(2, 2, 2, 7, 9).double().requires_grad_()
    matrices = homographies(2, 7, 9, ON, seed=5)
    assert torch.autograd.gradcheck(lambda x: warp(x, matrices), (images,))


# --- the draws ------------------------------------------------------------------------------------


def test_crops_keep_livesketchs_area_range_and_square_aspect():
    size, settings = 256, AugmentSettings(enabled=True, perspective_probability=0.0)
    matrices = homographies(400, size, size, settings, seed=6)
    scale_x, scale_y = matrices[:, 0, 0], matrices[:, 1, 1]
    left = matrices[:, 0, 2] - 0.5 * scale_x + 0.5  # the crop's column j and width w, from C
    assert torch.equal(scale_x, scale_y)  # ratio (1, 1): square crops of a square frame
    fraction = scale_x * scale_y  # h·w / (H·W)
    lowest = ((math.sqrt(0.4) * size - 0.5) / size) ** 2  # 0.4 up to the rounding of w to pixels
    assert fraction.min() >= lowest and fraction.max() <= 1
    assert fraction.min() < 0.45 and fraction.max() > 0.95  # the whole range is drawn
    assert (left >= 0).all() and (left + scale_x * size <= size).all()


def test_a_crop_that_never_fits_falls_back_to_the_centre():
    # A 16 × 64 frame cannot hold a square of 90 % of its area: 10 tries, then the centre square.
    crop = draw_crop(64, 16, (0.9, 1.0), (1.0, 1.0), torch.Generator().manual_seed(7))
    assert torch.equal(crop, crop_matrix(24, 0, 16, 16, 64, 16))


def test_perspective_corners_move_inward_by_at_most_the_distortion_times_half_the_size():
    height, width = 96, 128
    full_frame = dict(crop_scale=(1.0, 1.0), crop_ratio=(width / height, width / height))
    settings = AugmentSettings(enabled=True, **full_frame)  # C = I, so M = P
    matrices = homographies(300, height, width, settings, seed=8)
    corners = torch.tensor([[0, 0, 1], [width - 1, 0, 1], [width - 1, height - 1, 1], [0, height - 1, 1]])
    moved = torch.linalg.solve(matrices[:, None], corners.double()[None, ..., None])[..., 0]  # (n, 4, 3)
    moved = moved[..., :2] / moved[..., 2:]
    inward = (moved - corners[:, :2]) * torch.tensor([[1, 1], [-1, 1], [-1, -1], [1, -1]])  # (n, 4, 2)
    limit = torch.tensor([0.5 * width / 2, 0.5 * height / 2], dtype=torch.float64)  # 32, 24 px
    assert (inward >= -1e-6).all() and (inward <= limit + 1e-6).all()
    assert (inward.amax((0, 1)) > limit - 1e-6).all()  # the largest moves are drawn


def test_the_perspective_is_drawn_with_its_probability_and_before_the_crop():
    half = AugmentSettings(enabled=True, perspective_probability=0.5)
    matrices = homographies(400, 32, 32, half, seed=9)
    warped = (matrices[:, 2, :2] != 0).any(1).double().mean()  # a perspective has a bottom row
    assert 0.4 < warped < 0.6
    gen, again = torch.Generator().manual_seed(10), torch.Generator().manual_seed(10)
    m = draw_homography(32, 40, ON, gen)
    assert float(torch.rand(1, generator=again, dtype=torch.float64)) < 1.0  # the coin
    p = draw_perspective(32, 40, 0.5, again)
    c = draw_crop(32, 40, (0.4, 1.0), (1.0, 1.0), again)
    assert torch.equal(m, p @ c)
    assert torch.equal(gen.get_state(), again.get_state())


def test_draws_are_deterministic_for_a_seed():
    assert torch.equal(homographies(4, 64, 64, ON, seed=11), homographies(4, 64, 64, ON, seed=11))
    assert not torch.equal(homographies(4, 64, 64, ON, seed=11), homographies(4, 64, 64, ON, seed=12))


def test_disabled_returns_the_input_and_draws_nothing():
    clips, gen = rand(2, 3, 3, 16, 16), torch.Generator().manual_seed(13)
    before = gen.get_state()
    assert augment(clips, AugmentSettings(enabled=False), gen) is clips
    assert torch.equal(gen.get_state(), before)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"crop_scale": (0.0, 1.0)}, "crop scale"),
        ({"crop_scale": (0.8, 0.4)}, "crop scale"),
        ({"crop_ratio": (0.0, 1.0)}, "aspect ratios"),
        ({"perspective": 1.0}, "perspective distortion"),
        ({"perspective_probability": 1.5}, "perspective distortion"),
    ],
)
def test_bad_settings_are_refused(change, message):
    with pytest.raises(Doodle4DError, match=message):
        augment(rand(1, 3, 8, 8), AugmentSettings(enabled=True, **change), torch.Generator())


def test_a_bad_layout_is_a_callers_bug():
    with pytest.raises(ValueError, match="homographies"):
        warp(rand(3, 8, 8), eye(3))
    with pytest.raises(ValueError, match="homographies"):
        warp(rand(2, 3, 8, 8), eye(3))


# --- with the guidances and Stage II (tiny models) ------------------------------------------------


def sds_parts(kind: str):
    """(settings class, guidance class, loader, tiny model fixture, prompt, input shape, views) of
    the image or the video guidance."""
    if kind == "image":
        from doodle4d.core.config.requests import SDSettings
        from doodle4d.core.guidance.sd import StableDiffusionGuidance
        from doodle4d.core.guidance.sd_loading import load_sd_components

        return (
            SDSettings,
            StableDiffusionGuidance,
            load_sd_components,
            "tiny_sd_eps",
            "a horse",
            (
                (3, 3, 64, 64),
                ["front", "left", "back"],
            ),
        )
    from doodle4d.core.guidance.video import VideoSDSettings, VideoSDSGuidance, load_video_components

    return (
        VideoSDSettings,
        VideoSDSGuidance,
        load_video_components,
        "tiny_t2v_eps",
        "a horse galloping",
        (
            (2, 4, 3, 64, 64),
            ["front", "right"],
        ),
    )


@pytest.mark.models
@pytest.mark.parametrize("kind, seed", [("image", 0), ("video", 1)])
def test_sds_with_augmentation_gives_finite_nonzero_gradients_for_every_image(
    kind: str, seed: int, request: pytest.FixtureRequest
):
    """Image SDS (each view) and video SDS (each frame of each view), augmented, give finite
    gradients that reach every image, and not those of the same run without augmentation."""
    settings_class, guidance_class, load, fixture, prompt, (shape, views) = sds_parts(kind)
    components = load(str(request.getfixturevalue(fixture)), torch.device("cpu"), torch.float32)

    def input_grad(augment: AugmentSettings) -> torch.Tensor:
        settings = settings_class(resolution=64, device="cpu", augment=augment)
        guidance = guidance_class(settings, prompt, components=components)
        images = rand(*shape).requires_grad_()
        out = guidance(images, views, step=0, total=4, generator=torch.Generator().manual_seed(seed))
        out.loss.backward()
        return images.grad

    grad = input_grad(ON)
    per_image = grad.abs().flatten(len(shape) - 3).sum(-1)  # (V,) images or (V, K) frames
    assert torch.isfinite(grad).all() and (per_image > 0).all()
    assert not torch.allclose(grad, input_grad(AugmentSettings(enabled=False)))


def _sketch(n: int = 6) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    start = (torch.rand(n, 3, generator=gen) * 2 - 1) * 0.25
    steps = torch.randn(n, 3, 3, generator=gen) * 0.06
    return torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1)  # (N, 4, 3)


@pytest.mark.models
def test_stage2_with_augmentation_resumes_bit_identically(
    tiny_t2v_eps: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    import doodle4d.core.guidance.video as video_module
    from doodle4d.core.guidance.video import VideoSDSettings, VideoSDSGuidance
    from doodle4d.core.optim.stage2 import Stage2Settings, run_stage2

    warped: list[bool] = []  # per guidance call: did the clips change?

    def spy(images, settings, generator):
        out = augment(images, settings, generator)
        warped.append(not torch.equal(out, images))
        return out

    monkeypatch.setattr(video_module, "augment", spy)
    video = VideoSDSettings(model=str(tiny_t2v_eps), resolution=64, device="cpu")
    guidance = VideoSDSGuidance(video, "a horse galloping")
    assert guidance.settings.augment.enabled  # the default for video SDS
    settings = Stage2Settings(
        iterations=4,
        lr=1e-2,
        num_frames=4,
        preview_every=2,
        checkpoint_every=3,
        local_ramp=Schedule(0.0, 1.0, start_at=0.0),
        camera=CameraSettings(width=64, height=64),
    )
    static = _sketch()
    full = run_stage2(guidance, static, settings, seed=3)
    assert warped == [True] * 4

    token = CancelToken()

    def cancel_at_two(event: ProgressReport) -> None:
        if event.iteration == 2:
            token.cancel()

    ckpt = tmp_path / "stage2.ckpt"
    part = run_stage2(
        guidance, static, settings, seed=3, progress=cancel_at_two, cancel=token, checkpoint=ckpt
    )
    assert part.cancelled and part.iterations_done == 2
    resumed = run_stage2(guidance, static, settings, seed=3, checkpoint=ckpt)
    assert np.array_equal(resumed.frames, full.frames)
    assert resumed.history == full.history
    assert not ckpt.exists()
