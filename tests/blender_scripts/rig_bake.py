"""In a fresh Blender (BLENDER_USER_RESOURCES empty): install the extension zip and check the rig
bake, its fewer keys and the edits read back, through the operators (``bpy.ops.doodle4d.bake``,
``import_sketch``, ``export_sketch``) and ``blender_data.documents``. Every position is what Blender
evaluates (``scene.frame_set``, world space: the object's transform applied to its spline points).
Each check asserts with a message; the script prints ``OK`` once all have passed.

argv: zip, work folder, VERSION_PREFIX (e.g. ``4.5``; empty for any)
"""

import importlib
import json
import math
import sys
from pathlib import Path

import bpy
import numpy as np
from bpy_extras import anim_utils

zip_path, work = sys.argv[1], Path(sys.argv[2])
version = sys.argv[3] if len(sys.argv) > 3 else ""
assert bpy.app.version_string.startswith(version), f"Blender {bpy.app.version_string}, not {version}"
MODULE = "bl_ext.user_default.doodle4d"
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert MODULE in bpy.context.preferences.addons, f"{MODULE} not enabled after install"
objects = importlib.import_module(f"{MODULE}.blender_data.objects")
documents = importlib.import_module(f"{MODULE}.blender_data.documents")
rig = importlib.import_module(f"{MODULE}.bake.rig")
SketchDocument = importlib.import_module(f"{MODULE}.core.document.sketch").SketchDocument

N, K = 16, 24
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bench.bake_keys import random_static, smooth_motion  # noqa: E402  (the bench's motions)

TRANSFORMS = {(path, axis) for path in ("location", "rotation_euler", "scale") for axis in range(3)}


# --- motions ------------------------------------------------------------------------------------------


def make_motion(wobble: float, loop: bool = False, turn_axes=(0.35, 0.2, 1.4), seed: int = 5):
    """(static (N, 4, 3), frames (K, N, 4, 3)): bench/bake_keys.py's smooth similarity motion with a
    per-point wobble of amplitude ``wobble``."""
    static = random_static(N, seed)
    return static, smooth_motion(static, K, wobble, loop, turn_axes)


def document_json(static, frames, loop: bool = False) -> str:
    settings = {"motion": {"stage2": {"loop": True}}} if loop else {}
    return SketchDocument(control_points=static, frames=frames, settings=settings, prompt="a test").to_json()


# --- reading what Blender shows ----------------------------------------------------------------------


def channelbag(owner):
    anim = owner.animation_data
    if anim is None or anim.action is None or anim.action_slot is None:
        return None
    return anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot)


def fcurves_of(owner) -> dict:
    bag = channelbag(owner)
    return {} if bag is None else {(f.data_path, f.array_index): f for f in bag.fcurves}


def key_count(obj) -> int:
    return sum(len(f.keyframe_points) for owner in (obj, obj.data) for f in fcurves_of(owner).values())


def shown_at(obj, number: float) -> np.ndarray:
    """(N, 4, 3) world-space control points at a scene frame, as Blender evaluates them."""
    bpy.context.scene.frame_set(int(number))
    return np.array(objects.curve_control_points(obj))


def worst_error(obj, frames, start: int, step: int) -> float:
    """The largest distance of any control point from the document's, over every keyed frame."""
    return max(
        float(np.linalg.norm(shown_at(obj, start + k * step) - frames[k], axis=-1).max())
        for k in range(len(frames))
    )


def make_sketch(name: str, static, frames, loop: bool = False):
    obj = objects.build_curve_object(name, static.tolist(), document_json(static, frames, loop))
    view_layer = bpy.context.view_layer
    for other in view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    return obj


# --- the checks --------------------------------------------------------------------------------------


def check_rig_matches_the_document_and_the_points_bake() -> None:
    """Exact bakes (tolerance 0): the rig shows the document's frames, as the points bake does."""
    static, frames = make_motion(wobble=0.02)
    size = rig.sketch_size(static)
    rigged = make_sketch("Rig Exact", static, frames)
    bpy.ops.doodle4d.bake(bake_mode="RIG", key_tolerance=0.0, start_frame=1, frame_step=3)
    points = make_sketch("Points Exact", static, frames)
    bpy.ops.doodle4d.bake(bake_mode="POINTS", key_tolerance=0.0, start_frame=1, frame_step=3)
    object_curves = fcurves_of(rigged)
    assert set(object_curves) == TRANSFORMS, f"the rig's object F-curves: {sorted(object_curves)}"
    for channel, fcurve in object_curves.items():
        assert len(fcurve.keyframe_points) == K, f"{channel}: {len(fcurve.keyframe_points)} keys, not {K}"
    assert len(fcurves_of(rigged.data)) == N * 18, f"{len(fcurves_of(rigged.data))} point F-curves"
    assert fcurves_of(points) == {}, "the points bake keyed the object's transform"
    assert rigged["doodle4d_bake_mode"] == "RIG" and points["doodle4d_bake_mode"] == "POINTS"
    for k in range(K):
        number = 1 + 3 * k
        a, b = shown_at(rigged, number), shown_at(points, number)
        off = np.linalg.norm(a - frames[k], axis=-1).max() / size
        assert off < 1e-5, f"the rig at frame {number} is {off:.3g} × its size off the document"
        off = np.linalg.norm(b - frames[k], axis=-1).max() / size
        assert off < 1e-5, f"the points bake at frame {number} is {off:.3g} × its size off the document"
        off = np.linalg.norm(a - b, axis=-1).max() / size
        assert off < 1e-5, f"rig and points bakes differ by {off:.3g} × the size at frame {number}"
    # At rest (frame 0 is the static sketch): the origin at the strokes' centre, no turn, scale 1,
    # and the spline points relative to it.
    bpy.context.scene.frame_set(1)
    centre = static.reshape(-1, 3).mean(axis=0)
    assert np.allclose(rigged.location, centre, atol=1e-6), f"origin {list(rigged.location)}, not {centre}"
    assert np.allclose(rigged.rotation_euler, 0.0, atol=1e-6), f"rotation {list(rigged.rotation_euler)}"
    assert np.allclose(rigged.scale, 1.0, atol=1e-6), f"scale {list(rigged.scale)}"
    assert rigged.rotation_mode == "XYZ", rigged.rotation_mode
    local = np.array(
        [
            [list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)]
            for a, b in (s.bezier_points for s in rigged.data.splines)
        ]
    )
    assert np.allclose(local, static - centre, atol=1e-6), "the spline points at rest are not relative to it"
    # Half-way, the object has turned: its rotation is the fitted one, within a small fraction.
    bpy.context.scene.frame_set(1 + 3 * (K - 1))
    assert np.allclose(rigged.rotation_euler, (0.35, 0.2, 1.4), atol=0.02), f"{list(rigged.rotation_euler)}"
    print(f"exact: rig and points bakes within 1e-5 of the size at all {K} frames")


def check_fewer_keys_within_the_tolerance() -> None:
    """The default bake (the panel's: RIG, 1e-3 of the size) keys far fewer frames; every keyed
    frame still shows the document within √3 × the tolerance; the replica of Blender's curve that
    chose the keys agrees with Blender's own evaluation at every scene frame."""
    static, frames = make_motion(wobble=0.004)
    size = rig.sketch_size(static)
    obj = make_sketch("Rig Reduced", static, frames)
    settings = bpy.context.scene.doodle4d
    defaults = (settings.bake_mode, settings.key_tolerance)
    assert defaults[0] == "RIG" and abs(defaults[1] - 1e-3) < 1e-9, f"the panel's defaults are {defaults}"
    bpy.ops.doodle4d.bake(start_frame=1, frame_step=3)
    assert obj["doodle4d_bake_mode"] == "RIG", obj["doodle4d_bake_mode"]
    tolerance = obj["doodle4d_key_tolerance"]
    assert abs(tolerance - 1e-3 * size) < 1e-9 * size, f"tolerance {tolerance}, not 1e-3 × {size}"
    keys, full = key_count(obj), N * 18 * K
    assert keys < full / 3, f"{keys} keys: not fewer than a third of the {full} a key per frame makes"
    error = worst_error(obj, frames, 1, 3)
    assert error <= math.sqrt(3) * tolerance * 1.0001, f"{error} off the document, over √3 × {tolerance}"
    assert set(fcurves_of(obj)) == TRANSFORMS, f"the object's F-curves: {sorted(fcurves_of(obj))}"
    for owner in (obj, obj.data):
        for channel, fcurve in fcurves_of(owner).items():
            assert fcurve.auto_smoothing == "NONE", f"{channel}: smoothing {fcurve.auto_smoothing}"
            handle_types = {k.handle_left_type for k in fcurve.keyframe_points}
            assert handle_types == {"AUTO_CLAMPED"}, f"{channel}: handles {handle_types}"
            key_frames = [k.co[0] for k in fcurve.keyframe_points]
            values = [k.co[1] for k in fcurve.keyframe_points]
            assert len(key_frames) <= K, f"{channel} has {len(key_frames)} keys"
            scene_frames = np.arange(-2.0, 3.0 * K + 4.0, 0.5)
            replica = rig.evaluate_keys(key_frames, values, scene_frames)
            blender = np.array([fcurve.evaluate(f) for f in scene_frames])
            scale = max(1.0, float(np.abs(values).max()))
            gap = float(np.abs(replica - blender).max())
            assert gap < 2e-5 * scale, f"{channel}: the replica is {gap} off Blender's curve"
    # A point channel that needs no keys has none: its value is on the point.
    point_curves = len(fcurves_of(obj.data))
    counts = objects.bake_curve_frames(obj, frames, 1, 3, rest=static)  # the same bake, from Python
    assert counts["settled"] == 0, f"Blender's check had to add {counts['settled']} keys"
    assert counts["keys"] == keys and len(fcurves_of(obj.data)) == point_curves, (
        f"re-baked: {counts['keys']} keys and {len(fcurves_of(obj.data))} point F-curves, not "
        f"{keys} and {point_curves}"
    )
    print(f"reduced: {keys} keys instead of {full}, {error / size:.3g} of the size off at worst")


def check_a_rigid_motion_keys_only_the_object() -> None:
    """Without local motion the points need no keys: the object's 9 F-curves carry it all."""
    static, frames = make_motion(wobble=0.0)
    obj = make_sketch("Rig Rigid", static, frames)
    bpy.ops.doodle4d.bake(start_frame=1, frame_step=3)
    assert fcurves_of(obj.data) == {}, f"{len(fcurves_of(obj.data))} point F-curves for a rigid motion"
    curves = fcurves_of(obj)
    assert set(curves) == TRANSFORMS, f"{sorted(curves)}"
    counts = {f"{path}[{axis}]": len(f.keyframe_points) for (path, axis), f in curves.items()}
    assert all(n < K for n in counts.values()), f"keys per channel {counts}"
    tolerance = obj["doodle4d_key_tolerance"]
    error = worst_error(obj, frames, 1, 3)
    assert error <= math.sqrt(3) * tolerance * 1.0001, f"{error} off, over √3 × {tolerance}"
    print(f"rigid: only the object keyed ({sum(counts.values())} keys), {error:.3g} off at worst")


def check_a_loop_cycles() -> None:
    """A looping motion: a closing key one step after the last frame and a Cycles modifier on every
    keyed F-curve, so the motion repeats seamlessly."""
    static, frames = make_motion(wobble=0.004, loop=True)
    obj = make_sketch("Rig Loop", static, frames, loop=True)
    bpy.ops.doodle4d.bake(start_frame=1, frame_step=3)
    end = 1 + 3 * K
    for owner in (obj, obj.data):
        for channel, fcurve in fcurves_of(owner).items():
            if len(fcurve.keyframe_points) == 1:
                continue  # a constant object channel
            kinds = [m.type for m in fcurve.modifiers]
            assert kinds == ["CYCLES"], f"{channel}: modifiers {kinds}"
            last = fcurve.keyframe_points[-1].co
            first = fcurve.keyframe_points[0].co
            assert last[0] == end and abs(last[1] - first[1]) < 1e-7, f"{channel}: closing key {list(last)}"
    tolerance = obj["doodle4d_key_tolerance"]
    error = worst_error(obj, frames, 1, 3)
    later = worst_error(obj, frames, 1 + 3 * K, 3)  # the second time round
    assert max(error, later) <= math.sqrt(3) * tolerance * 1.0001, f"{error}, {later} off over two loops"
    print(f"loop: {key_count(obj)} keys, {max(error, later):.3g} off at worst over two loops")


def check_rebake_replaces_only_its_own_channels() -> None:
    """An animator's extra channels (the object's viewport colour, the curve's bevel) survive every
    re-bake; the bake's own are replaced, never doubled; POINTS drops the rig, RIG brings it back."""
    static, frames = make_motion(wobble=0.004)
    obj = make_sketch("Rig Rebake", static, frames)
    bpy.ops.doodle4d.bake(start_frame=1, frame_step=3)
    extra = {("o", "color", 0), ("d", "bevel_depth", 0)}

    def ours(owner: str) -> dict:
        """The bake's own F-curves of the object ("o") or its curve ("d"), with their key counts."""
        curves = fcurves_of(obj if owner == "o" else obj.data)
        return {c: len(f.keyframe_points) for c, f in curves.items() if (owner, *c) not in extra}

    first = {"o": ours("o"), "d": ours("d")}
    obj.color = (1.0, 0.0, 0.0, 1.0)
    obj.keyframe_insert("color", index=0, frame=1)
    obj.color = (0.0, 0.0, 0.0, 1.0)
    obj.keyframe_insert("color", index=0, frame=20)
    obj.data.keyframe_insert("bevel_depth", frame=1)

    def extras_stay(when):
        assert len(fcurves_of(obj)[("color", 0)].keyframe_points) == 2, f"the colour keys {when}"
        assert len(fcurves_of(obj.data)[("bevel_depth", 0)].keyframe_points) == 1, f"the bevel key {when}"

    bpy.ops.doodle4d.bake(start_frame=1, frame_step=3)
    assert ours("o") == first["o"] and ours("d") == first["d"], "a re-bake changed its F-curves"
    extras_stay("after a re-bake")
    bpy.ops.doodle4d.bake(bake_mode="POINTS", start_frame=1, frame_step=3)
    assert ours("o") == {}, f"the POINTS bake left the rig: {sorted(ours('o'))}"
    assert np.allclose(obj.location, 0.0) and np.allclose(obj.scale, 1.0), "the object is not back home"
    extras_stay("after a POINTS bake")
    error = worst_error(obj, frames, 1, 3)
    assert error <= math.sqrt(3) * obj["doodle4d_key_tolerance"] * 1.0001, f"POINTS bake {error} off"
    bpy.ops.doodle4d.bake(bake_mode="RIG", start_frame=1, frame_step=3)
    assert ours("o") == first["o"] and ours("d") == first["d"], "RIG again differs from RIG"
    extras_stay("after RIG again")
    print("re-bake: only the bake's own F-curves replaced")


def check_edits_read_back() -> None:
    """Halve the rig's rotation F-curves: the document read back (Export, Bake) turns half as far."""
    static, frames = make_motion(wobble=0.004, turn_axes=(0.0, 0.0, 1.6))
    size = rig.sketch_size(static)
    obj = make_sketch("Rig Edited", static, frames)
    start, step = 5, 2
    bpy.ops.doodle4d.bake(start_frame=start, frame_step=step)
    assert (obj["doodle4d_start_frame"], obj["doodle4d_frame_step"]) == (start, step), "bake times not stored"
    unedited = documents.document_of(obj)
    assert np.array_equal(unedited.frames, frames), "an unedited bake does not read back as the document"
    # What the scene shows before the edit, per frame: the object's transform and the local points.
    before = []
    for k in range(K):
        bpy.context.scene.frame_set(start + k * step)
        local = np.array(
            [
                [list(a.co), list(a.handle_right), list(b.handle_left), list(b.co)]
                for a, b in (s.bezier_points for s in obj.data.splines)
            ]
        )
        before.append((np.array(obj.location), np.array(obj.rotation_euler), np.array(obj.scale), local))
    for (path, _), fcurve in fcurves_of(obj).items():
        if path == "rotation_euler":
            for key in fcurve.keyframe_points:
                key.co[1] *= 0.5
                key.handle_left[1] *= 0.5
                key.handle_right[1] *= 0.5
            fcurve.update()
    edited = documents.document_of(obj).frames
    for k, (location, euler, scale, local) in enumerate(before):
        expected = location + (local * scale) @ rig.euler_xyz_matrices(0.5 * euler).T
        off = np.linalg.norm(edited[k] - expected, axis=-1).max() / size
        assert off < 1e-5, f"frame {k}: read back {off:.3g} × the size off the half turn"
    _, turned, _, _ = rig.fit_similarities(static, frames)
    _, halved, _, _ = rig.fit_similarities(static, edited)
    angles, half_angles = rig.rotation_angle(turned), rig.rotation_angle(halved)
    assert angles[-1] > 1.5, f"the original turns {angles[-1]} rad"
    gap = float(np.abs(half_angles - 0.5 * angles).max())
    assert gap < 2e-3, f"the read-back turn is {gap} rad off half the original's: {half_angles} vs {angles}"
    # Export writes the edited motion; Bake keys it again, at the panel's frames, read at the old.
    path = work / "edited.json"
    bpy.ops.doodle4d.export_sketch(filepath=str(path))
    exported = np.array(json.loads(path.read_text(encoding="utf-8"))["frames"])
    assert np.allclose(exported, edited, atol=1e-6 * size), "Export did not write the edited motion"
    settings = bpy.context.scene.doodle4d
    assert (settings.start_frame, settings.frame_step) == (1, 3), "not the panel's default frames"
    bpy.ops.doodle4d.bake()
    assert (obj["doodle4d_start_frame"], obj["doodle4d_frame_step"]) == (1, 3), "new bake times not stored"
    error = worst_error(obj, edited, 1, 3)
    assert error <= math.sqrt(3) * obj["doodle4d_key_tolerance"] * 1.0001, f"re-baked edit {error} off"
    stored = SketchDocument.from_json(obj["doodle4d_sketch"])
    assert np.allclose(stored.frames, edited), "the re-baked object does not store the edited motion"
    print(f"edits: half the turn read back ({gap:.2g} rad off), exported and re-baked")


def check_a_forgotten_bake_reads_the_documents_frames() -> None:
    """What Animate does when it does not bake: the record dropped, the document's new frames are the
    motion, whatever the old keys show."""
    static, frames = make_motion(wobble=0.004)
    obj = make_sketch("Rig Forgotten", static, frames)
    bpy.ops.doodle4d.bake()
    for (path, _), fcurve in fcurves_of(obj).items():
        if path == "location":
            for key in fcurve.keyframe_points:
                key.co[1] += 1.0
            fcurve.update()
    moved = documents.document_of(obj).frames
    off = np.linalg.norm(moved - (frames + 1.0), axis=-1).max()
    assert off <= math.sqrt(3) * obj["doodle4d_key_tolerance"] * 1.0001, f"moved keys read back {off} off"
    objects.forget_bake(obj)
    assert objects.bake_info(obj) is None, "the bake's record is still there"
    assert np.array_equal(documents.document_of(obj).frames, frames), "a forgotten bake still reads the keys"


def check_import_bakes_in_the_panels_mode() -> None:
    static, frames = make_motion(wobble=0.004)
    path = work / "motion.json"
    path.write_text(document_json(static, frames), encoding="utf-8")
    bpy.ops.doodle4d.import_sketch(filepath=str(path))
    imported = bpy.context.view_layer.objects.active
    assert set(fcurves_of(imported)) == TRANSFORMS, f"Import's rig: {sorted(fcurves_of(imported))}"
    settings = bpy.context.scene.doodle4d
    error = worst_error(imported, frames, settings.start_frame, settings.frame_step)
    assert error <= math.sqrt(3) * imported["doodle4d_key_tolerance"] * 1.0001, f"import {error} off"
    settings.bake_mode = "POINTS"
    bpy.ops.doodle4d.import_sketch(filepath=str(path))
    imported = bpy.context.view_layer.objects.active
    assert fcurves_of(imported) == {} and imported["doodle4d_bake_mode"] == "POINTS", "POINTS import"
    settings.bake_mode = "RIG"
    # A looping document (as its settings say) is imported cycling.
    static, frames = make_motion(wobble=0.004, loop=True)
    path.write_text(document_json(static, frames, loop=True), encoding="utf-8")
    bpy.ops.doodle4d.import_sketch(filepath=str(path))
    imported = bpy.context.view_layer.objects.active
    cycling = [
        [m.type for m in f.modifiers]
        for owner in (imported, imported.data)
        for f in fcurves_of(owner).values()
        if len(f.keyframe_points) > 1
    ]
    assert cycling and all(kinds == ["CYCLES"] for kinds in cycling), f"imported loop: {cycling}"


def check_saved_and_reopened() -> None:
    """The keys, the bake's record and the document survive save and reload; read back unedited."""
    path = work / "rig.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects["Rig Reduced"]
    static, frames = make_motion(wobble=0.004)
    assert objects.bake_info(obj)["mode"] == "RIG", "the bake's record is gone"
    assert np.array_equal(documents.document_of(obj).frames, frames), "reopened, it reads back otherwise"
    error = worst_error(obj, frames, 1, 3)
    assert error <= math.sqrt(3) * obj["doodle4d_key_tolerance"] * 1.0001, f"reopened {error} off"


bpy.ops.wm.read_homefile(use_empty=True)
check_rig_matches_the_document_and_the_points_bake()
check_fewer_keys_within_the_tolerance()
check_a_rigid_motion_keys_only_the_object()
check_a_loop_cycles()
check_rebake_replaces_only_its_own_channels()
check_edits_read_back()
check_a_forgotten_bake_reads_the_documents_frames()
check_import_bakes_in_the_panels_mode()
check_saved_and_reopened()
print("OK")
