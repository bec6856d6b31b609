"""The rasterizer against its dense oracle, the analytic integral of eq. 1, and autograd."""

import math

import pytest
import torch

from doodle4d.core.geometry.cameras import CameraSettings, canonical_cameras
from doodle4d.core.render.raster import (
    RasterSettings,
    _Footprint,
    depth_cue_rgb,
    rasterize,
    rasterize_dense,
    render,
)

FIVE = ["front", "left", "right", "back", "top"]


@pytest.fixture
def two_threads():
    """At least two torch threads for one test, and the worker's own count again after it (the
    suite's pytest-xdist workers run one thread each: left at two, every later test of that worker
    would share the machine's two cores with the other worker's tests twice over)."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(2, before))
    yield
    torch.set_num_threads(before)


def random_strokes(n: int, seed: int, spread: float = 0.3, step: float = 0.1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    start = (torch.rand(n, 3, generator=gen) * 2 - 1) * spread
    steps = torch.randn(n, 3, 3, generator=gen) * step
    return torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1).double()  # (N, 4, 3)


def line(p0, p1, fractions=(0.0, 1 / 3, 2 / 3, 1.0)) -> torch.Tensor:
    """A straight 2D stroke from p0 to p1 with control points at the given fractions: (1, 1, 4, 2)."""
    p0, p1 = torch.tensor(p0, dtype=torch.float64), torch.tensor(p1, dtype=torch.float64)
    return torch.stack([p0 + f * (p1 - p0) for f in fractions])[None, None]


@pytest.mark.parametrize("orthographic", [False, True])
@pytest.mark.parametrize("width", [1.0, 2.7])
def test_fast_equals_dense(orthographic, width):
    cams = canonical_cameras(FIVE, CameraSettings(width=40, height=32, orthographic=orthographic))
    cams = cams.to("cpu", torch.float64)
    strokes = random_strokes(7, seed=3, spread=0.5)  # some strokes leave the frame
    settings = RasterSettings.from_sigma(width, 32)  # sigma = width pixels
    fast = render(strokes, cams, settings, with_depth=True)
    dense = render(strokes, cams, settings, with_depth=True, dense=True)
    assert fast.ink.shape == (5, 32, 40)
    assert fast.ink.max() > 0.5
    assert (fast.ink - dense.ink).abs().max() < 1e-4
    assert (fast.image - dense.image).abs().max() < 1e-4
    assert (fast.depth - dense.depth).abs().max() < 1e-4


def test_fast_equals_dense_gradients():
    cams = canonical_cameras(FIVE[:4], CameraSettings(width=24, height=24)).to("cpu", torch.float64)
    a = random_strokes(4, seed=1).requires_grad_()
    b = a.detach().clone().requires_grad_()
    target = torch.rand(4, 24, 24, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ((render(a, cams).ink - target) ** 2).sum().backward()
    ((render(b, cams, dense=True).ink - target) ** 2).sum().backward()
    assert a.grad.abs().max() > 0
    assert torch.allclose(a.grad, b.grad, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("sigma", [1.5, 3.0])
def test_straight_stroke_cross_section_matches_integral_of_kernel(sigma):
    """∫ w(√(h² + s²)) ds = (16/15)σ(1 − h²/σ²)^{5/2}; normalised by its centre value."""
    height, width = 40, 100
    settings = RasterSettings.from_sigma(sigma, height)
    y0 = 20.3
    ink = rasterize(line((-50.0, y0), (150.0, y0)), height, width, settings).ink[0]
    rows = torch.arange(height, dtype=torch.float64) + 0.5
    h = (rows - y0).abs()
    expected = torch.clamp(1 - h**2 / sigma**2, min=0) ** 2.5
    assert (ink[:, 50] - expected).abs().max() < 1e-2
    # Along the line the ink is the same everywhere: no gaps between samples.
    assert ink[20, 5:95].min() > 0.98 * ink[20, 5:95].max()


def test_ink_does_not_depend_on_control_point_spacing():
    height = width = 64
    settings = RasterSettings.from_sigma(2.0, height)  # sigma = 2 px
    even = rasterize(line((8.0, 30.0), (56.0, 30.0)), height, width, settings).ink.sum()
    bunched = rasterize(
        line((8.0, 30.0), (56.0, 30.0), fractions=(0.0, 0.02, 0.05, 1.0)), height, width, settings
    ).ink.sum()
    assert abs(float(bunched / even) - 1) < 0.02
    # Total ink ≈ length × the cross-section's integral σ·5π/16 (ends add a little).
    expected = 48 * 2.0 * 5 * math.pi / 16
    assert abs(float(even) / expected - 1) < 0.05


def test_gradcheck_float64():
    cams = canonical_cameras(["front", "right"], CameraSettings(width=10, height=9, distance=1.5))
    cams = cams.to("cpu", torch.float64)
    strokes = (random_strokes(2, seed=5, spread=0.1, step=0.08)).requires_grad_()
    settings = RasterSettings.from_sigma(2.2, 9)

    def ink(points: torch.Tensor) -> torch.Tensor:
        return render(points, cams, settings).ink

    assert ink(strokes).sum() > 0
    assert torch.autograd.gradcheck(ink, (strokes,), eps=1e-6, atol=1e-5)


def test_gradient_step_moves_stroke_towards_target():
    cams = canonical_cameras(["front"], CameraSettings(width=64, height=64))
    stroke = torch.tensor([[[-0.2, 0.0, 0.0], [-0.07, 0.0, 0.0], [0.07, 0.0, 0.0], [0.2, 0.0, 0.0]]])
    wide = RasterSettings.from_sigma(2.0, 64)
    target = render(stroke + torch.tensor([0.0, 0.0, 0.02]), cams, wide).image.detach()  # up
    points = stroke.clone().requires_grad_()
    ((render(points, cams, wide).image - target) ** 2).sum().backward()
    with torch.no_grad():
        moved = points - 1e-4 * points.grad / points.grad.abs().max()
    assert (moved[..., 2] > 0).all()
    before = ((render(stroke, cams, wide).image - target) ** 2).sum()
    after = ((render(moved, cams, wide).image - target) ** 2).sum()
    assert after < before


def test_degenerate_and_behind_camera_strokes_are_finite():
    settings = CameraSettings(width=32, height=32, distance=1.5)
    cams = canonical_cameras(["front", "back", "top"], settings)
    points = torch.tensor(
        [
            [[0.1, 0.0, 0.1]] * 4,  # all four control points equal
            [[0.0, -1.5, 0.0]] * 4,  # exactly at the front camera
            [[0.0, -3.0, 0.0], [0.0, -2.0, 0.1], [0.0, -1.0, 0.0], [0.1, 0.0, 0.0]],  # behind it
            [[0.0, 0.0, 1.5], [0.1, 0.0, 1.5], [0.2, 0.0, 1.5], [0.3, 0.0, 1.5]],  # in the top camera
        ]
    ).requires_grad_()
    out = render(points, cams, with_depth=True)
    assert torch.isfinite(out.image).all() and torch.isfinite(out.depth).all()
    out.image.sum().backward()
    assert torch.isfinite(points.grad).all()


def test_depth_cue_colours_order_near_to_far():
    cams = canonical_cameras(["front"], CameraSettings(width=64, height=64))
    near = [[-0.2, -0.3, 0.1], [-0.1, -0.3, 0.1], [0.0, -0.3, 0.1], [0.1, -0.3, 0.1]]
    far = [[-0.2, 0.3, -0.1], [-0.1, 0.3, -0.1], [0.0, 0.3, -0.1], [0.1, 0.3, -0.1]]
    out = render(torch.tensor([near, far]), cams, RasterSettings.from_sigma(2.0, 64), with_depth=True)
    rgb = depth_cue_rgb(out)
    assert rgb.shape == (1, 3, 64, 64)
    assert 0 <= rgb.min() and rgb.max() <= 1
    near_px = out.ink[0] == out.ink[0][:32].max()
    far_px = out.ink[0] == out.ink[0][32:].max()
    # The near stroke is blue-ish (blue > red), the far one orange (red > blue).
    assert rgb[0, 2][near_px].mean() > rgb[0, 0][near_px].mean()
    assert rgb[0, 0][far_px].mean() > rgb[0, 2][far_px].mean()


def test_batched_frames_render_view_major():
    cams = canonical_cameras(["front", "right"], CameraSettings(width=16, height=16))
    frames = random_strokes(3, seed=2).float()[None].repeat(5, 1, 1, 1)  # (K, N, 4, 3)
    frames[2] += 0.05
    out = render(frames, cams)
    assert out.image.shape == (10, 16, 16)
    single = render(frames[2], cams).image
    assert torch.allclose(out.image[2], single[0]) and torch.allclose(out.image[7], single[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    cams = canonical_cameras(FIVE, CameraSettings(width=64, height=64))
    strokes = random_strokes(8, seed=4).float()
    cpu = render(strokes, cams).ink
    gpu = render(strokes.cuda(), cams.to("cuda")).ink.cpu()
    assert (cpu - gpu).abs().max() < 1e-4


def test_dense_and_fast_agree_on_raw_2d_points():
    gen = torch.Generator().manual_seed(7)
    points = torch.rand(2, 3, 4, 2, generator=gen, dtype=torch.float64) * 30
    a = rasterize(points, 30, 30)
    b = rasterize_dense(points, 30, 30, chunk=97)
    assert (a.ink - b.ink).abs().max() < 1e-10


@pytest.mark.parametrize("height", [224, 256, 512])
def test_default_stroke_has_the_stated_width_at_half_maximum(height):
    """The default stroke, rendered alone, is 1.3 % of the image height wide at half its ink (the
    README's figure, LiveSketch's 2.94 px at 224²), measured on the rendered pixels: a long
    slanted line gives pixels at every distance from its centre line, and the half-ink distance
    is read off their (distance, ink) profile."""
    settings = RasterSettings()
    assert settings.line_width == pytest.approx(0.013)
    angle = math.radians(17.0)
    direction = torch.tensor([math.cos(angle), math.sin(angle)], dtype=torch.float64)
    centre = torch.tensor([height / 2 + 0.37, height / 2 - 0.21], dtype=torch.float64)
    reach = 2 * height
    stroke = line((centre - reach * direction).tolist(), (centre + reach * direction).tolist())
    ink = rasterize(stroke, height, height, settings).ink[0]  # (H, W)
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64) + 0.5,
        torch.arange(height, dtype=torch.float64) + 0.5,
        indexing="ij",
    )
    normal = torch.tensor([-direction[1], direction[0]])
    distance = ((xs - centre[0]) * normal[0] + (ys - centre[1]) * normal[1]).abs().flatten()
    near = distance < 3 * settings.sigma(height)
    distance, value = distance[near], ink.flatten()[near]
    order = distance.argsort()
    distance, value = distance[order], value[order]
    assert value[0] > 0.99  # full ink on the centre line
    cross = int((value < 0.5).nonzero()[0])  # the first pixel below half ink, nearest-first
    d0, d1, v0, v1 = distance[cross - 1], distance[cross], value[cross - 1], value[cross]
    half = d0 + (v0 - 0.5) / (v0 - v1) * (d1 - d0)
    fwhm = 2 * float(half)
    assert fwhm == pytest.approx(0.013 * height, rel=0.02), (fwhm, 0.013 * height)


@pytest.mark.slow
def test_the_gradient_repeats_bit_for_bit(two_threads):
    """A seeded run must repeat exactly: the rasterizer's backward may not depend on the order in
    which parallel threads accumulate (a gather by repeated indices did: 14 of 40 repeats of this
    check differed in the last bits)."""
    cams = canonical_cameras(["front", "right"], CameraSettings(width=64, height=64))
    strokes = random_strokes(48, seed=4, spread=0.3, step=0.2).float()  # ~10⁴ samples
    target = torch.rand(2, 64, 64, generator=torch.Generator().manual_seed(1))

    def gradient() -> torch.Tensor:
        points = strokes.clone().requires_grad_()
        ((render(points, cams).ink - target) ** 2).sum().backward()
        return points.grad

    first = gradient()
    assert all(torch.equal(gradient(), first) for _ in range(20))


@pytest.mark.parametrize("sigma", [1.0, 1.5, 2.7, 3.38, 6.7631, 13.2])
def test_footprint_holds_every_pixel_within_sigma_of_a_sample(sigma):
    """The fast path adds a sample's ink only to its footprint's pixels: every pixel whose centre
    lies within σ of the sample must be one of them, wherever the sample lies in its pixel."""
    foot = _Footprint.build(sigma)
    offsets = range(foot.low, foot.low + foot.size)
    held = {(oy, ox) for oy in offsets for ox in offsets}
    # a kept sample lies within σ of the image: its footprint stays inside the canvas's margin
    assert math.floor(-sigma - foot.shift) + foot.low >= -foot.pad
    assert math.ceil(sigma - foot.shift) - 1 + foot.low + foot.size - 1 < foot.pad
    assert foot.size <= 2 * math.ceil(sigma + 0.5) - 1  # never more than the square before
    gen = torch.Generator().manual_seed(0)
    for x, y in torch.rand(400, 2, generator=gen, dtype=torch.float64).tolist() + [[0.0, 0.0], [0.5, 0.5]]:
        position = (100 + x, 100 + y)
        base = [math.floor(c - foot.shift) for c in position]
        near = {
            (py - base[1], px - base[0])
            for py in range(80, 120)
            for px in range(80, 120)
            if (px + 0.5 - position[0]) ** 2 + (py + 0.5 - position[1]) ** 2 < sigma**2
        }
        assert near <= held


def crossing_strokes(n: int, seed: int) -> torch.Tensor:
    """Strokes through the middle of the frame, so that they cross and the ink goes above 1."""
    gen = torch.Generator().manual_seed(seed)
    ends = (torch.rand(n, 2, 3, generator=gen, dtype=torch.float64) * 2 - 1) * 0.35
    fractions = torch.tensor([0.0, 1 / 3, 2 / 3, 1.0], dtype=torch.float64)[None, :, None]
    bend = torch.randn(n, 4, 3, generator=gen, dtype=torch.float64) * 0.02
    return ends[:, :1] + fractions * (ends[:, 1:] - ends[:, :1]) + bend  # (N, 4, 3)


@pytest.mark.parametrize("sigma", [2.7, 6.7631])  # 6.76 px: the default width at 512²
def test_fast_equals_dense_for_image_and_depth_gradients(sigma):
    """The fused backward against autograd through the dense reference, for a loss on the
    saturated image (ink above 1 where strokes cross) and on the depth map together."""
    cams = canonical_cameras(FIVE[:4], CameraSettings(width=48, height=40)).to("cpu", torch.float64)
    settings = RasterSettings.from_sigma(sigma, 40)
    target = torch.rand(4, 40, 48, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    grads, outputs = [], []
    for dense in (False, True):
        points = crossing_strokes(6, seed=3).requires_grad_()
        out = render(points, cams, settings, with_depth=True, dense=dense)
        (((out.image - target) ** 2).sum() + (out.depth * target).sum()).backward()
        grads.append(points.grad)
        outputs.append(out)
    fast, dense = outputs
    assert fast.ink.max() > 1.5  # the clamp's gradient is exercised
    assert (fast.image - dense.image).abs().max() < 1e-10
    assert (fast.depth - dense.depth).abs().max() < 1e-9
    assert grads[0].abs().max() > 0
    assert torch.allclose(grads[0], grads[1], atol=1e-9, rtol=1e-7)


def test_unsaturated_image_gradient_equals_dense():
    cams = canonical_cameras(["front", "left"], CameraSettings(width=32, height=32)).to("cpu", torch.float64)
    settings = RasterSettings.from_sigma(2.0, 32, saturate=False)
    grads = []
    for dense in (False, True):
        points = crossing_strokes(4, seed=5).requires_grad_()
        out = render(points, cams, settings, dense=dense)
        ((out.image - 0.3) ** 2 + out.ink).sum().backward()  # both outputs carry a gradient
        grads.append(points.grad)
    assert torch.allclose(grads[0], grads[1], atol=1e-9, rtol=1e-7)


def test_strokes_outside_every_view_draw_nothing_and_have_zero_gradient():
    cams = canonical_cameras(["front", "right"], CameraSettings(width=16, height=16))
    points = (random_strokes(3, seed=1).float() + 40.0).requires_grad_()  # far outside the frame
    out = render(points, cams, with_depth=True)
    assert (out.image == 1).all() and (out.ink == 0).all() and (out.depth == 0).all()
    (out.image.sum() + out.depth.sum()).backward()
    assert (points.grad == 0).all()


@pytest.mark.slow
def test_the_image_and_gradient_repeat_bit_for_bit_with_depth(two_threads):
    """20 repeats of a render with depth and two threads: the same bits every time, the images, the
    depth maps and the gradient alike (the canvas adds run in one fixed order)."""
    cams = canonical_cameras(FIVE[:4], CameraSettings(width=96, height=96))
    strokes = crossing_strokes(24, seed=8).float()
    target = torch.rand(4, 96, 96, generator=torch.Generator().manual_seed(3))
    settings = RasterSettings.from_sigma(6.0, 96)

    def run() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        points = strokes.clone().requires_grad_()
        out = render(points, cams, settings, with_depth=True)
        (((out.image - target) ** 2).sum() + out.depth.mean()).backward()
        return out.image.detach(), out.depth.detach(), points.grad

    first = run()
    for _ in range(20):
        assert all(torch.equal(a, b) for a, b in zip(run(), first, strict=True))


def test_a_retained_graph_gives_the_same_gradient_again():
    """The backward reuses the forward's canvas for ∂L/∂ink; a second backward through a retained
    graph must not see what the first one left there."""
    cams = canonical_cameras(["front", "right"], CameraSettings(width=32, height=32))
    points = crossing_strokes(5, seed=4).float().requires_grad_()
    out = render(points, cams, RasterSettings.from_sigma(2.5, 32), with_depth=True)
    loss = ((out.image - 0.5) ** 2).sum() + out.depth.mean()
    (first,) = torch.autograd.grad(loss, points, retain_graph=True)
    (second,) = torch.autograd.grad(loss, points)
    assert first.abs().max() > 0 and torch.equal(first, second)


def test_renders_whose_graphs_are_alive_at_once_each_keep_their_own_canvas():
    """The canvases kept from call to call (``_CanvasPool``) are handed out again only once the
    graph that used one is gone: three renders alive together give each its own gradient."""
    cameras = canonical_cameras(["front", "right"], CameraSettings(width=48, height=48))
    strokes = [random_strokes(4, seed).float().requires_grad_() for seed in range(3)]
    alone = []
    for points in strokes:
        (render(points, cameras).image.square().sum()).backward()
        alone.append(points.grad.clone())
        points.grad = None
    losses = [render(points, cameras).image.square().sum() for points in strokes]
    for loss in reversed(losses):
        loss.backward()
    for points, grad in zip(strokes, alone, strict=True):
        assert torch.equal(points.grad, grad)


def test_a_canvas_is_reused_once_its_graph_is_gone_and_comes_back_zeroed():
    from doodle4d.core.render.raster import _CanvasPool

    pool, like = _CanvasPool(per_shape=2), torch.zeros(1)
    first = pool.zeros((2, 8, 8), like)
    first.fill_(5.0)
    second = pool.zeros((2, 8, 8), like)  # the first is still held here
    assert second.data_ptr() != first.data_ptr()
    pointer = first.data_ptr()
    del first
    again = pool.zeros((2, 8, 8), like)
    assert again.data_ptr() == pointer and not again.any()
