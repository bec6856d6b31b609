"""The settings a document recorded, read back for what shows it (previews, exports, metrics,
Blender's objects): at a path of its settings dict, defaults where it records none or what this
version refuses; and the stroke width and frame scale they imply.
"""

from __future__ import annotations

import math
from typing import Any

from ..errors import Doodle4DError
from .fields import T, from_dict, known_fields


def recorded_settings(recorded: Any, cls: type[T], *path: str) -> T:
    """The ``cls`` settings a document recorded at ``path`` of its settings dict (e.g. ``"motion",
    "stage2"``, as ``core.optim.pipeline.settings_record`` writes them), so previews, exports, metrics
    and Blender's objects see the sketch as its guidance did. Keys this version does not know (an
    older document's, e.g. ``stroke_width``) are left out; a document with none, or with values
    this version refuses, gets the defaults."""
    node = recorded
    for key in path:
        node = node.get(key) if isinstance(node, dict) else None
    try:
        settings = from_dict(cls, known_fields(cls, node if isinstance(node, dict) else {}))
        if hasattr(settings, "validate"):
            settings.validate()
    except (Doodle4DError, TypeError, ValueError):
        return cls()
    return settings


def stroke_radius(recorded: Any) -> float:
    """Half a stroke's width in scene units (metres): the recorded Stage I stroke width (a
    fraction of the image height) times what the image height spans at the Stage I camera's
    target, so GLB tubes and Blender's curves are as thick as the strokes the guidance saw. A
    sketch of a mesh was drawn in the mesh's unit frame: its width is scaled into the mesh's
    units (``mesh_frame`` scale)."""
    from .settings import CameraSettings, RasterSettings

    raster = recorded_settings(recorded, RasterSettings, "stage1", "raster")
    camera = recorded_settings(recorded, CameraSettings, "stage1", "camera")
    return 0.5 * raster.line_width * camera.visible_height() * frame_scale(recorded)


def frame_scale(recorded: Any) -> float:
    """Mesh units per unit-frame unit of a sketch of a mesh (``settings["mesh_frame"]``), else 1."""
    frame = recorded.get("mesh_frame") if isinstance(recorded, dict) else None
    try:
        scale = float(frame["scale"]) if isinstance(frame, dict) else 1.0
    except (KeyError, TypeError, ValueError):
        return 1.0
    return scale if math.isfinite(scale) and scale > 0 else 1.0
