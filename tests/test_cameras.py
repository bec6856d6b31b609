"""Projection conventions in Blender's axes (Z up, front from −Y), and Stage II's framing."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from doodle4d.core.config.fields import to_dict
from doodle4d.core.config.requests import AnimateRequest, Stage2Settings
from doodle4d.core.document.exports import write_motion_gifs
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import (
    MOTION_VIEWS,
    PLANE_AXES,
    SHARED_AXIS,
    CameraSettings,
    canonical_cameras,
    motion_camera_settings,
    motion_cameras,
)
from doodle4d.core.render.raster import rasterize, render

SETTINGS = CameraSettings(width=200, height=100)


def pixel(view: str, point, **kwargs) -> tuple[float, float]:
    cams = canonical_cameras([view], CameraSettings(width=200, height=100, **kwargs))
    uv, _ = cams.project(torch.tensor(point, dtype=torch.float32))
    return float(uv[0, 0]), float(uv[0, 1])


@pytest.mark.parametrize("orthographic", [False, True])
def test_origin_projects_to_centre(orthographic):
    cams = canonical_cameras(["front", "right", "back", "left", "top"], SETTINGS)
    uv, depth = cams.project(torch.zeros(3))
    assert torch.allclose(uv, torch.tensor([100.0, 50.0]).expand(5, 2), atol=1e-4)
    assert torch.allclose(depth, torch.full((5,), SETTINGS.distance))


@pytest.mark.parametrize("orthographic", [False, True])
def test_screen_axes(orthographic):
    kw = {"orthographic": orthographic}
    # +X is right of centre from the front, left of centre from the back.
    assert pixel("front", [0.1, 0, 0], **kw)[0] > 100
    assert pixel("back", [0.1, 0, 0], **kw)[0] < 100
    # +Y is right of centre from the right (+X) view, left of centre from the left view.
    assert pixel("right", [0, 0.1, 0], **kw)[0] > 100
    assert pixel("left", [0, 0.1, 0], **kw)[0] < 100
    # +Z is above centre (smaller v) in all four side views; +Y above centre from the top.
    for view in ("front", "right", "back", "left"):
        u, v = pixel(view, [0, 0, 0.1], **kw)
        assert v < 50 and abs(u - 100) < 1e-3
    assert pixel("top", [0, 0.1, 0], **kw)[1] < 50
    assert pixel("top", [0.1, 0, 0], **kw)[0] > 100


def test_depth_and_perspective():
    cams = canonical_cameras(["front"], SETTINGS)
    pts = torch.tensor([[0.1, -0.5, 0.0], [0.1, 0.5, 0.0]])  # nearer and farther along +Y
    uv, depth = cams.project(pts)
    assert torch.allclose(depth[0], torch.tensor([1.0, 2.0]))
    # The nearer point lands farther from the centre.
    assert uv[0, 0, 0] - 100 > uv[0, 1, 0] - 100 > 0
    # The focal length follows the vertical field of view: tan(fov/2) at distance d is half height.
    import math

    edge = SETTINGS.distance * math.tan(math.radians(SETTINGS.fov_deg) / 2)
    uv, _ = cams.project(torch.tensor([0.0, 0.0, edge]))
    assert abs(float(uv[0, 1])) < 1e-3


def test_orthographic_ignores_depth():
    cams = canonical_cameras(["front"], CameraSettings(width=200, height=100, orthographic=True))
    uv, _ = cams.project(torch.tensor([[0.1, -0.5, 0.0], [0.1, 0.5, 0.0]]))
    assert torch.allclose(uv[0, 0], uv[0, 1])


def test_motion_planes_are_the_screen_axes():
    """Stage II's planes: the front view shows (x, z), the right view (y, z)."""
    for view, (a, b) in PLANE_AXES.items():
        cams = canonical_cameras([view], CameraSettings(width=100, height=100, orthographic=True))
        origin, _ = cams.project(torch.zeros(3))
        step_a, step_b = torch.zeros(3), torch.zeros(3)
        step_a[a], step_b[b] = 0.1, 0.1
        ua, _ = cams.project(step_a)
        ub, _ = cams.project(step_b)
        assert float(ua[0, 0] - origin[0, 0]) > 0 and abs(float(ua[0, 1] - origin[0, 1])) < 1e-4
        assert float(ub[0, 1] - origin[0, 1]) < 0 and abs(float(ub[0, 0] - origin[0, 0])) < 1e-4


def test_per_view_points():
    cams = canonical_cameras(["front", "back"], SETTINGS)
    pts = torch.tensor([[[0.1, 0.0, 0.0]], [[0.1, 0.0, 0.0]]])  # (V, 1, 3)
    uv, _ = cams.project(pts, per_view=True)
    assert uv.shape == (2, 1, 2) and uv[0, 0, 0] > 100 > uv[1, 0, 0]


def test_bad_camera_settings():
    with pytest.raises(Doodle4DError, match="Unknown view"):
        canonical_cameras(["sideways"])
    with pytest.raises(Doodle4DError):
        CameraSettings(distance=0)
    with pytest.raises(Doodle4DError):
        CameraSettings(fov_deg=180)


# ----------------------------------------------------------------------- Stage II's framing


def stroke_sketch(n: int = 8, seed: int = 0, offset=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """N random cubic strokes (N, 4, 3), away from the origin with ``offset``."""
    gen = torch.Generator().manual_seed(seed)
    start = (torch.rand(n, 3, generator=gen) * 2 - 1) * 0.25
    steps = torch.randn(n, 3, 3, generator=gen) * 0.06
    points = torch.cat([start[:, None], start[:, None] + steps.cumsum(1)], 1)
    return points + torch.tensor(offset)


def random_rotations(k: int, seed: int = 0) -> torch.Tensor:
    """(K, 3, 3) rotations about random axes by random angles (QR of Gaussian matrices)."""
    gen = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(k, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    q[torch.linalg.det(q) < 0, :, 0] *= -1
    return q.float()


def jittered_frames(static: torch.Tensor, k: int = 4, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return static + 0.02 * torch.randn(k, *static.shape, generator=gen)


def test_framing_rule_is_the_ball_that_holds_every_rotation():
    """Centre = mean control point (the global motion's pivot); half-extent = the largest distance
    of a control point from it × (1 + frame_margin); one extent for both views."""
    static = stroke_sketch(offset=(0.4, -0.3, 0.2))
    settings = Stage2Settings()
    camera = motion_camera_settings(static, settings)
    centre = static.reshape(-1, 3).mean(0)
    radius = float((static.reshape(-1, 3) - centre).norm(dim=-1).max())
    assert camera.orthographic and (camera.width, camera.height) == (256, 256)
    assert np.allclose(camera.target, centre.numpy())
    assert math.isclose(camera.ortho_half_extent, radius * (1 + settings.frame_margin), rel_tol=1e-6)
    cams = motion_cameras(static, settings)
    assert cams.names == list(MOTION_VIEWS) and cams.settings == camera
    uv, depth = cams.project(centre)
    assert torch.allclose(uv, torch.tensor([128.0, 128.0]).expand(2, 2), atol=1e-4)
    assert (depth > 0).all()
    # The settings the user gave are not changed.
    assert settings.camera.ortho_half_extent is None and settings.camera.target == (0.0, 0.0, 0.0)
    # A set extent, or a perspective camera, is the user's framing: used as it is.
    fixed = replace(settings, camera=replace(settings.camera, ortho_half_extent=0.7))
    assert motion_camera_settings(static, fixed) == fixed.camera
    perspective = replace(settings, camera=replace(settings.camera, orthographic=False))
    assert motion_camera_settings(static, perspective) == perspective.camera
    # A sketch collapsed to one point keeps the camera's default extent.
    dot = motion_camera_settings(torch.ones(2, 4, 3), settings)
    assert dot.ortho_half_extent == pytest.approx(1.5 * math.tan(math.radians(20)))
    with pytest.raises(Doodle4DError, match="finite"):
        motion_camera_settings(torch.full((1, 4, 3), float("nan")), settings)


@pytest.mark.parametrize("view", MOTION_VIEWS)
def test_a_move_along_the_depth_axis_leaves_the_view_unchanged(view):
    """Orthographic Stage II (the default camera): moving every control point of every frame along
    the view's depth axis (y for the front, x for the right) by different amounts changes nothing
    in that view's frames, bit for bit; the other view does change."""
    settings = Stage2Settings()
    static = stroke_sketch()
    cameras = motion_cameras(static, settings)  # fitted once, on the static sketch, as a run does
    frames = jittered_frames(static)
    depth_axis = 1 if view == "front" else 0
    assert depth_axis not in PLANE_AXES[view]
    moved = frames.clone()
    gen = torch.Generator().manual_seed(5)
    moved[..., depth_axis] += 0.3 * torch.randn(moved.shape[:-1], generator=gen)
    k = len(frames)
    before = render(frames, cameras, settings.raster).image.view(2, k, 256, 256)
    after = render(moved, cameras, settings.raster).image.view(2, k, 256, 256)
    index = MOTION_VIEWS.index(view)
    assert before[index].min() < 0.5  # there are strokes to see
    assert torch.equal(before[index], after[index])
    assert not torch.equal(before[1 - index], after[1 - index])


def test_front_and_side_images_are_the_plane_drawings():
    """The front image is the drawing of the (x, z) plane coordinates, the side image that of
    (y, z): u = W/2 + (a − c_a)·f, v = H/2 − (z − c_z)·f with f = (H/2)/half_extent."""
    settings = Stage2Settings(camera=CameraSettings(width=96, height=80, orthographic=True))
    static = stroke_sketch(offset=(0.3, 0.5, -0.2))
    frames = jittered_frames(static, k=3)
    cameras = motion_cameras(static, settings)
    centre = torch.tensor(cameras.settings.target)
    f = (80 / 2) / cameras.settings.ortho_half_extent
    rendered = render(frames, cameras, settings.raster).image.view(2, 3, 80, 96)
    for index, view in enumerate(MOTION_VIEWS):
        a, z = PLANE_AXES[view]
        assert z == SHARED_AXIS
        u = 96 / 2 + (frames[..., a] - centre[a]) * f
        v = 80 / 2 - (frames[..., z] - centre[z]) * f
        by_hand = rasterize(torch.stack([u, v], -1), 80, 96, settings.raster).image  # (K, H, W)
        assert by_hand.min() < 0.5
        assert torch.allclose(rendered[index], by_hand, atol=1e-5)


def test_framing_holds_every_frame_of_a_turning_sketch():
    """Any rotation of the sketch about its centre stays inside the image, with room to spare:
    24 random turns of a sketch away from the origin, rendered through the framing fitted to the
    static sketch, leave no ink on the image's border band."""
    settings = Stage2Settings()
    static = stroke_sketch(n=16, seed=3, offset=(1.0, -2.0, 0.5))
    centre = static.reshape(-1, 3).mean(0)
    rotations = random_rotations(24)
    frames = torch.einsum("kij,npj->knpi", rotations, static - centre) + centre  # (24, N, 4, 3)
    cameras = motion_cameras(static, settings)
    uv, _ = cameras.project(frames)  # (2, 24, N, 4, 2)
    reach = (uv - 128).abs().amax()
    assert reach <= 128 / (1 + settings.frame_margin) + 1e-3  # inside the margin, every frame, both views
    ink = render(frames, cameras, settings.raster).ink.view(2, 24, 256, 256)
    band = 12  # ~5 % of the image on every side
    border = torch.ones(256, 256, dtype=torch.bool)
    border[band:-band, band:-band] = False
    assert float(ink[..., border].max()) == 0.0
    assert float(ink.amax((-1, -2)).min()) > 0.5  # and every frame of both views shows the sketch


def test_perspective_is_still_available():
    """With ``orthographic=False`` the Stage II views are today's perspective cameras, looking at
    the camera's target: a move in depth changes the front view."""
    camera = CameraSettings(width=64, height=64, orthographic=False)
    settings = Stage2Settings(camera=camera)
    static = stroke_sketch()
    cameras = motion_cameras(static, settings)
    reference = canonical_cameras(MOTION_VIEWS, camera)
    assert torch.equal(cameras.eye, reference.eye) and torch.equal(cameras.rotation, reference.rotation)
    moved = static.clone()
    moved[..., 1] += 0.3  # away from the front camera
    before = render(static, cameras, settings.raster).image[0]
    after = render(moved, cameras, settings.raster).image[0]
    assert float((before - after).abs().max()) > 0.1


def _gif_ink_boxes(path) -> list[tuple[int, int, int, int]]:
    boxes = []
    with Image.open(path) as gif:
        for index in range(gif.n_frames):
            gif.seek(index)
            grey = np.asarray(gif.convert("L"), dtype=np.float32) / 255
            rows, cols = np.nonzero(grey < 0.9)
            boxes.append((int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())))
    return boxes


def _turned(static: torch.Tensor, degrees: float) -> torch.Tensor:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return static @ torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("case", ["shrinks", "drifts out of Stage II's frame", "turns", "stands still"])
def test_motion_gifs_frame_the_moving_sketch(tmp_path, case):
    """Every frame's strokes in both GIFs (no ink on the border) and the motion's extent filling
    most of the picture: the union of the frames' ink spans at least 75 % of the size in one
    direction, whatever Stage II's own frame made of it (a small sketch in a wide margin, a
    sketch that drifts beyond that frame, one that turns, one that stands still)."""
    static = stroke_sketch(offset=(0.5, 0.2, -0.3))
    k = 5
    centre = static.reshape(-1, 3).mean(0)
    if case == "shrinks":
        frames = torch.stack([centre + (static - centre) * (1 - 0.1 * i) for i in range(k)])
    elif case == "drifts out of Stage II's frame":
        frames = torch.stack([static + torch.tensor([0.3 * i, 0.0, 0.2 * i]) for i in range(k)])
    elif case == "turns":
        frames = torch.stack([_turned(static, 90 * i / (k - 1)) for i in range(k)])
    else:
        frames = static.expand(k, -1, -1, -1).clone()
    recorded = {"motion": to_dict(AnimateRequest(stage2=Stage2Settings(frame_margin=1.0)))}
    document = SketchDocument(static.numpy(), frames=frames.numpy(), fps=8.0, settings=recorded)
    size = 96
    for path in write_motion_gifs(document, tmp_path, size=size):
        boxes = _gif_ink_boxes(path)
        assert len(boxes) == k
        for top, bottom, left, right in boxes:
            assert top > 0 and left > 0 and bottom < size - 1 and right < size - 1, (path.name, boxes)
        top, bottom = min(b[0] for b in boxes), max(b[1] for b in boxes)
        left, right = min(b[2] for b in boxes), max(b[3] for b in boxes)
        assert max(bottom - top, right - left) >= 0.75 * size, (path.name, case, boxes)
