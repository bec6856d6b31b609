"""File → Export → 4-Doodle Motion: the active sketch, with its motion, as an animated glTF (.glb)
or USD curves (.usda / .usd / .usdc), written by ``core.document.interchange``.

Blender's own Python may lack pygltflib or pxr: then the file is written by the backend Python (the
worker's ``export`` request, which loads no model), so the same menu works in a stock Blender.
"""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..backend.worker_client import WorkerFailed, WorkerJob
from ..blender_data import documents
from ..core.document.interchange import write_motion
from ..core.errors import Doodle4DError
from ..core.files import file_to_write
from ..core.worker.protocol import Export, Exported
from .sketch_files import sketch_selected

FORMATS = (
    ("GLB", "glTF Binary (.glb)", "Tube meshes, a morph target per frame and one weights animation", ".glb"),
    ("USDA", "USD Text (.usda)", "BasisCurves (cubic Bézier) with a time sample per frame", ".usda"),
    ("USDC", "USD Binary (.usdc)", "BasisCurves (cubic Bézier) with a time sample per frame", ".usdc"),
)
SUFFIX = {key: suffix for key, _, _, suffix in FORMATS}
EXPORT_TIMEOUT_S = 120


def export_through_worker(document, path: str) -> None:
    """The export done by the backend Python, for a Blender whose Python lacks the libraries."""
    from ..preferences import backend_python

    job = WorkerJob(backend_python(), Export(document=document.to_dict(), path=path))
    try:
        job.run_until_done(answers=(Exported.kind,), timeout=EXPORT_TIMEOUT_S)
    except WorkerFailed as exc:
        raise Doodle4DError(str(exc)) from exc
    except TimeoutError:
        raise Doodle4DError(
            f"The backend did not write {path} in {EXPORT_TIMEOUT_S} s; check it in the preferences."
        ) from None


class DOODLE4D_OT_export_motion(bpy.types.Operator, ExportHelper):
    """Write the active sketch with its motion as an animated glTF or as USD curves"""

    bl_idname = "doodle4d.export_motion"
    bl_label = "Export 4-Doodle Motion"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.usda;*.usd;*.usdc", options={"HIDDEN"})
    file_format: EnumProperty(
        name="Format", items=[item[:3] for item in FORMATS], default="GLB", description="File format"
    )

    @classmethod
    def poll(cls, context):
        return sketch_selected(cls, context)

    def check(self, context):
        """Keep the file name's suffix in step with the format chosen (as Blender's exporters do)."""
        self.filename_ext = SUFFIX[self.file_format]
        return super().check(context)

    def execute(self, context):
        try:  # no file name at all would become a hidden ".glb" in the working folder
            path = str(file_to_write(bpy.path.abspath(self.filepath), SUFFIX[self.file_format]))
        except Doodle4DError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        try:
            document = documents.document_of(context.active_object)
            try:
                write_motion(document, path)
            except Doodle4DError as exc:
                if not isinstance(exc.__cause__, ImportError):
                    raise
                export_through_worker(document, path)
        except (Doodle4DError, RuntimeError, OSError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        frames = document.num_frames
        self.report({"INFO"}, f"Wrote {path}" + (f" ({frames} frames)" if frames else " (no motion)"))
        return {"FINISHED"}


def menu_export(self, context):
    self.layout.operator(DOODLE4D_OT_export_motion.bl_idname, text="4-Doodle Motion (.glb, .usd)")


classes = (DOODLE4D_OT_export_motion,)
