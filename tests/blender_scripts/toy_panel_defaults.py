"""In a fresh Blender with the extension installed: with *Video Model* (and *Image Model*) set to
``toy`` in the panel and the rest left at their defaults, the requests Generate, Sketch Selected
Mesh and Animate build take the toy priors' defaults, as the batch does for flags not given; a
value the artist changed in the panel, or an operator keyword argument a caller set, is kept.
Floats are stored by Blender in single precision: a float left at its default is not "changed".
Each check asserts with a message; prints ``OK`` at the end.

argv: zip, JSON of the toy defaults {"frames": 8, "motion_iterations": 100, "iterations": 200, ...}
"""

import importlib
import json
import sys

import bpy

zip_path, toy = sys.argv[1], json.loads(sys.argv[2])
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
job_requests = importlib.import_module(MODULE + ".properties.job_requests")
requests = importlib.import_module(MODULE + ".core.config.requests")
bpy.ops.wm.read_homefile(use_empty=True)
s = bpy.context.scene.doodle4d


class Caller:
    """An operator as a script calls it: ``set`` names the keyword arguments given."""

    def __init__(self, **given):
        self.__dict__.update(given)
        self.properties = self
        self._given = set(given)

    def is_property_set(self, name):
        return name in self._given


def animate(caller):
    keywords = job_requests.ANIMATE_KEYWORDS
    values = job_requests.option_values(caller, bpy.context, keywords)
    given = job_requests.set_by_user(caller, bpy.context, keywords)
    return given, requests.build_requests(values, motion_prompt="turning left", given=given)[1]


def generate(caller):
    keywords = job_requests.SKETCH_MESH_KEYWORDS
    values = job_requests.option_values(caller, bpy.context, keywords)
    given = job_requests.set_by_user(caller, bpy.context, keywords)
    return given, requests.build_requests(values, prompt="a cone", given=given)[0]


# At the panel's defaults (the paper's) nothing is the artist's choice.
given, request = animate(Caller())
assert given == set(), f"at the defaults, chosen: {sorted(given)}"
assert request.stage2.iterations == 1000 and request.stage2.num_frames == 24, "the paper's Stage II"

s.video_model, s.image_model = "toy", "toy"
given, request = animate(Caller())
assert given == {"video_model", "image_model"}, f"chosen with the toy models: {sorted(given)}"
assert request.stage2.iterations == toy["motion_iterations"], f"iterations {request.stage2.iterations}"
assert request.stage2.num_frames == toy["frames"], f"frames {request.stage2.num_frames}"
assert request.stage2.camera.width == toy["motion_size"], f"size {request.stage2.camera.width}"
assert request.video.guidance_scale == toy["motion_guidance_scale"], "the toy's motion guidance"
assert request.stage2.motion_search, "the toy video prior's motion search"
assert any(item.startswith("motion_iterations=") for item in request.toy_defaults), request.toy_defaults
given, request = generate(Caller())
assert request.stage1.iterations == toy["iterations"], f"Stage I iterations {request.stage1.iterations}"
assert "stroke_width" not in given, "a float at its default read back in single precision is not a choice"

# The artist's own values stay theirs.
s.motion_iterations, s.frames, s.stroke_width = 7, 12, 0.02
given, request = animate(Caller())
assert (request.stage2.iterations, request.stage2.num_frames) == (7, 12), "the panel's changed values"
assert request.stage2.camera.width == toy["motion_size"], "an unchanged option still takes the toy's"
assert abs(request.stage2.raster.line_width - 0.02) < 1e-6, "the changed stroke width"
s.motion_iterations, s.frames = 1000, 24  # back at the defaults
# A keyword argument a caller sets is a choice, even at the default's value.
given, request = animate(Caller(iterations=1000))
assert request.stage2.iterations == 1000 and "motion_iterations" in given, "a caller's iterations=1000"
assert request.stage2.num_frames == toy["frames"], "frames not given: the toy's"
print("OK")
