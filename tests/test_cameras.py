"""Projection conventions in Blender's axes (Z up, front from −Y)."""

import pytest
import torch

from core.cameras import PLANE_AXES, CameraSettings, canonical_cameras
from core.errors import Doodle4DError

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
