"""Cameras in Blender's axes: right-handed, Z up, metres.

The canonical views look at the origin (or a set target) from ``distance``:

======  ===========  ==============  ===========
view    camera at    screen right    screen up
======  ===========  ==============  ===========
front   −Y           +X              +Z
right   +X           +Y              +Z
back    +Y           −X              +Z
left    −X           −Y              +Z
top     +Z           +X              +Y
======  ===========  ==============  ===========

Pixel coordinates are (u, v): u to the right from the image's left edge, v down from its top edge,
in pixels; the centre of pixel (row i, column j) is (j + 0.5, i + 0.5). Depth is the distance along
the viewing direction, positive in front of the camera.

The paper projects the 3D control points and treats the result as a 2D cubic Bézier (the rational
weights are nearly equal when the camera is far compared with the sketch), which is what
:meth:`Cameras.project` is for.

Stage II's two views are :func:`motion_cameras`: by default orthographic, so the front image is
the drawing of the (x, z) plane coordinates and the side image that of (y, z) (eq. 4-5), framed
once per run on the static sketch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch

from ..config.requests import Stage2Settings
from ..config.settings import CameraSettings
from ..errors import Doodle4DError

# Eye direction (unit, from the target) and screen-up axis of each canonical view.
_VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "front": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "back": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
}
VIEW_NAMES: tuple[str, ...] = tuple(_VIEWS)

# Stage II's two projection planes in Blender axes: the front view sees (x, z), the side (right)
# view sees (y, z); z, the vertical, is the axis both share and the one averaged (eq. 6-9 of the
# paper, whose planes are (x, y) and (y, z) with y vertical). This is the one place the mapping lives.
MOTION_VIEWS: tuple[str, str] = ("front", "right")
PLANE_AXES: dict[str, tuple[int, int]] = {"front": (0, 2), "right": (1, 2)}
SHARED_AXIS = 2


class Cameras:
    """A batch of V cameras that all render at the same resolution.

    ``rotation``: (V, 3, 3), rows are the camera's right, up and forward axes in world space.
    ``eye``: (V, 3) camera positions.
    """

    def __init__(
        self,
        eye: torch.Tensor,
        rotation: torch.Tensor,
        settings: CameraSettings,
        names: Sequence[str] | None = None,
    ) -> None:
        self.eye = eye
        self.rotation = rotation
        self.settings = settings
        self.names = list(names) if names is not None else [f"view{i}" for i in range(len(eye))]
        s = settings
        if s.orthographic:
            self.focal = s.height / s.visible_height()  # pixels per metre
        else:
            self.focal = (s.height / 2) / math.tan(math.radians(s.fov_deg) / 2)  # pixels

    def __len__(self) -> int:
        return int(self.eye.shape[0])

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> Cameras:
        return Cameras(self.eye.to(device, dtype), self.rotation.to(device, dtype), self.settings, self.names)

    def project(self, points: torch.Tensor, per_view: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """World points to pixels.

        ``points``: (..., 3) shared by all views, or (V, ..., 3) with ``per_view``.
        Returns ``pixels`` (V, ..., 2) as (u, v) and ``depth`` (V, ...).
        Points at or behind the near plane are projected with their depth clamped to ``near``, so
        the result and its gradient stay finite; callers mask them with ``depth``.
        """
        eye, rot = self.eye.to(points), self.rotation.to(points)
        v = len(self)
        if per_view:
            if points.shape[0] != v:
                raise ValueError(f"per_view points need {v} leading entries, got {points.shape[0]}")
            extra = points.ndim - 2
            rel = points - eye.view(v, *([1] * extra), 3)
        else:
            extra = points.ndim - 1
            rel = points.unsqueeze(0) - eye.view(v, *([1] * extra), 3)
        cam = torch.einsum("vij,v...j->v...i", rot, rel)  # (V, ..., 3): right, up, forward
        depth = cam[..., 2]
        s = self.settings
        if s.orthographic:
            scale = torch.full_like(depth, self.focal)
        else:
            scale = self.focal / depth.clamp_min(s.near)
        u = s.width / 2 + cam[..., 0] * scale
        vv = s.height / 2 - cam[..., 1] * scale
        return torch.stack([u, vv], dim=-1), depth


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> torch.Tensor:
    """(3, 3) rotation whose rows are the camera's right, up and forward axes."""
    eye_t = torch.tensor(eye, dtype=torch.float64)
    forward = torch.tensor(target, dtype=torch.float64) - eye_t
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, torch.tensor(up, dtype=torch.float64))
    if right.norm() < 1e-9:
        raise Doodle4DError("The camera's up direction is parallel to its viewing direction.")
    right = right / right.norm()
    true_up = torch.linalg.cross(right, forward)
    return torch.stack([right, true_up, forward])


def canonical_cameras(views: Sequence[str], settings: CameraSettings | None = None) -> Cameras:
    """Cameras for the named canonical views ("front", "right", "back", "left", "top")."""
    settings = settings or CameraSettings()
    unknown = [name for name in views if name not in _VIEWS]
    if unknown:
        raise Doodle4DError(f"Unknown view {unknown[0]!r}; the views are {', '.join(VIEW_NAMES)}.")
    target = torch.tensor(settings.target, dtype=torch.float64)
    eyes, rotations = [], []
    for name in views:
        direction, up = _VIEWS[name]
        eye = target + settings.distance * torch.tensor(direction, dtype=torch.float64)
        eyes.append(eye)
        rotations.append(look_at(eye.tolist(), settings.target, up))
    return Cameras(torch.stack(eyes).float(), torch.stack(rotations).float(), settings, list(views))


def motion_camera_settings(
    static_points: np.ndarray | torch.Tensor, settings: Stage2Settings
) -> CameraSettings:
    """Stage II's camera settings for the static sketch ``static_points`` (N, 4, 3).

    Orthographic with ``ortho_half_extent`` unset (the default): the views look at the sketch's
    centre c (the mean of its control points, the point the motion field's global part turns
    about), and the half-extent (half the image height, in metres) is R·(1 + ``frame_margin``)
    with R = max ‖p − c‖ over the control points. A Bézier curve lies in the convex hull of its
    control points, so the whole sketch lies in the ball of radius R about c, and so does any
    rotation of it about c, in both views: a turn or a flip stays in frame, and the margin leaves
    room for the translation, scale and deformation the motion adds. One extent serves both views
    and every frame (fitted once, on the static sketch), so the images of a clip share one scale
    and a stroke's size in pixels does not depend on the view. The camera sits at least 2·extent
    from c, so depth stays positive for everything in frame (depth does not change an orthographic
    image; only the depth-coloured previews read it). A sketch with all points at one place keeps
    the camera's own default extent.

    Perspective, or an orthographic camera with ``ortho_half_extent`` set: ``settings.camera`` is
    used as it is (target, distance, field of view or extent), the framing the user chose; the
    perspective camera looks at ``target`` as every view does, where Stage I drew the sketch."""
    camera = settings.camera
    if not camera.orthographic or camera.ortho_half_extent is not None:
        return camera
    points = torch.as_tensor(np.asarray(static_points, dtype=np.float32)).reshape(-1, 3)
    if points.shape[0] == 0 or not torch.isfinite(points).all():
        raise Doodle4DError("Stage II frames a sketch of shape (N, 4, 3) with finite control points.")
    centre = points.mean(0)  # as MotionField computes it: float32, the same value
    radius = float((points - centre).norm(dim=-1).max())
    if radius > 0:
        half = radius * (1.0 + settings.frame_margin)
    else:
        half = camera.visible_height() / 2
    return replace(
        camera,
        target=tuple(float(c) for c in centre),
        ortho_half_extent=half,
        distance=max(camera.distance, 2.0 * half),
    )


def motion_cameras(static_points: np.ndarray | torch.Tensor, settings: Stage2Settings) -> Cameras:
    """The front and right cameras (:data:`MOTION_VIEWS`) of Stage II for the static sketch
    ``static_points`` (N, 4, 3), framed by :func:`motion_camera_settings`: the cameras the run
    renders its videos with, and those the motion GIFs are drawn with."""
    return canonical_cameras(MOTION_VIEWS, motion_camera_settings(static_points, settings))
