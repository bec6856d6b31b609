"""The batch's Blender files: ``scene.blend`` (the sketch as Curve and/or Grease Pencil objects,
its motion baked as keyframes; read back and checked, since Blender reports no full disk) and
``scene.abc`` (Blender's Alembic export of it). The only module of the batch that imports bpy, and
only when it builds one."""

from __future__ import annotations

import os
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

from ..core.files import atomic_path
from .plan import PromptFailed, one_line, short

SCENE_FPS = 24
BLENDER_PATH_BYTES = 1023  # Blender's FILE_MAX (1024, with the NUL): it cuts a longer path and saves there
# The longest name Blender is handed in a prompt's partial folder: atomic_path's ".scene.<8>.partial.abc"
# (scene.partial.blend, and the "scene.partial.blend@" Blender saves first, are shorter).
LONGEST_NAME = len(".scene.12345678.partial.abc")
FULL_DISK_BYTES = 64 << 20  # below this much free space a .blend cut short is blamed on the disk


def path_problem(out: Path, folders: list[str]) -> str | None:
    """Why Blender cannot write ``scene.blend`` and ``scene.abc`` under ``out`` (one sentence
    naming ``--out``), or None: a path with a backslash (Blender reads one as a separator, so the
    saved file cannot be read back) or one longer than Blender's paths. Checked before anything
    runs, as Blender itself would fail only after a prompt's whole run."""
    where = os.path.abspath(out)  # Blender makes a relative path absolute from the working folder
    shown = where if len(where) <= 80 else f"{where[:38]}…{where[-38:]}"
    if os.sep == "/" and "\\" in where:
        return (
            f"--out {shown} holds a backslash, which Blender reads as a folder separator, so it cannot "
            "read back the scene.blend it saves there: choose an --out without one."
        )
    longest = max(folders, key=lambda name: len(os.fsencode(name)), default="")
    size = len(os.fsencode(os.path.join(where, f".{longest}.partial", "x" * LONGEST_NAME)))
    if size > BLENDER_PATH_BYTES:
        return (
            f"--out {shown} is too long for Blender: its files for {short(longest)!r} would lie at a path "
            f"of {size:,} bytes, and Blender's paths hold at most {BLENDER_PATH_BYTES:,}; choose a shorter "
            "--out."
        )
    return None


@contextmanager
def quiet_stdout():
    """File descriptor 1 sent to the null device (Blender prints ``Info: Saved as ...`` there)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def save_blend(document, path: Path, name: str, output: str) -> list[str]:
    """scene.blend: the sketch as a Curve and/or Grease Pencil object with its motion baked.
    Returns the names of the objects saved. Blender reports no error when the disk fills (it
    saves a truncated file), so the file is read back and checked: :class:`PromptFailed`."""
    import bpy

    from ..blender_data import objects
    from ..core.config.recorded import stroke_radius

    with quiet_stdout():
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps = SCENE_FPS
        step = max(1, round(SCENE_FPS / document.fps))
        made = objects.build_sketch_objects(
            name,
            document.control_points,
            document.to_json(),
            output=output,
            frames=document.frames,
            start_frame=1,
            frame_step=step,
            depth_colours=True,
            pencil_name=f"{name} (pencil)",
            select=False,
            radius=stroke_radius(document.settings),
        )
        names = [obj.name for obj in made]
        partial = path.with_name(path.stem + ".partial.blend")
        try:  # copy: the file saved does not become Blender's current file (which it cannot reopen)
            bpy.ops.wm.save_as_mainfile(filepath=str(partial), check_existing=False, compress=True, copy=True)
        except RuntimeError as exc:  # Blender's report, e.g. "Cannot open file ... for writing"
            raise PromptFailed(f"scene.blend cannot be saved: {one_line(exc, 300)}") from exc
        defect = blend_defect(partial, names)
        if defect is None:
            save_alembic(document, path.with_name("scene.abc"), step, [o for o in made if o.type == "CURVE"])
    if defect is not None:
        free = shutil.disk_usage(
            path.parent
        ).free  # a disk that filled has little left, the partial file on it
        full = f"; {free:,} bytes are free on its disk: is it full?" if free < FULL_DISK_BYTES else ""
        raise PromptFailed(f"scene.blend was not written whole ({defect}{full})")
    partial.replace(path)
    return names


def save_alembic(document, path: Path, step: int, curves: list) -> None:
    """scene.abc, through Blender's own Alembic exporter: the sketch's Curve with its motion (every
    frame of the scene from 1 to the last key), for tools that take curves as Alembic. Only the
    Curve (the Grease Pencil object is the same strokes again, as polylines), re-keyed with no key
    reduction once scene.blend is saved, so the file holds the frames themselves."""
    import bpy

    from ..bake import rig
    from ..blender_data import objects

    if not curves:
        return
    if document.frames is not None:  # keyed exactly (no key reduction): Alembic gets the frames as they are
        for curve in curves:
            objects.bake_curve_frames(
                curve,
                document.frames,
                start_frame=1,
                frame_step=step,
                rest=document.control_points,
                key_tolerance=0.0,
                loop=rig.motion_loops(document.settings),
            )
    for obj in bpy.context.scene.objects:
        obj.select_set(obj in curves)
    last = 1 + (max(document.num_frames, 1) - 1) * step
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, last
    with atomic_path(path) as tmp:
        try:
            bpy.ops.wm.alembic_export(filepath=str(tmp), start=1, end=last, selected=False)
        except RuntimeError as exc:
            raise PromptFailed(f"scene.abc cannot be written: {one_line(exc, 300)}") from exc
        if tmp.stat().st_size == 0:
            raise PromptFailed("scene.abc was written empty; is the disk full?")


ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
SEEK_TABLE_MAGIC = 0x184D2A5E  # zstd's seekable format: the skippable frame that ends the file
SEEKABLE_MAGIC = 0x8F92EAB1


def blend_defect(path: Path, objects: list[str]) -> str | None:
    """Why the .blend at ``path`` is not the whole file Blender meant to write, or None. A
    compressed .blend (zstd's seekable format) must end with its seek table and be exactly as long
    as the frames it lists; an uncompressed one must end with its ENDB block; then Blender must
    read it back and find ``objects`` in it. (A truncated file fails the first check, and all but
    its last bytes also fail ``bpy.data.libraries.load``.)"""
    import bpy

    try:
        size = path.stat().st_size
        with open(path, "rb") as handle:
            head = handle.read(16)
            if head.startswith(ZSTD_MAGIC):
                defect = seek_table_defect(handle, size)
            elif head.startswith(b"BLENDER"):
                handle.seek(max(0, size - 64))
                defect = None if b"ENDB" in handle.read() else "it does not end with its ENDB block"
            else:
                defect = f"it is {size} bytes without a .blend header"
    except OSError as exc:
        return f"it cannot be read back: {exc.strerror or exc}"
    if defect is not None:
        return defect
    try:
        with bpy.data.libraries.load(str(path)) as (source, _):
            found = set(source.objects)
    except (OSError, RuntimeError) as exc:
        return f"Blender cannot read it back: {one_line(exc, 200)}"
    missing = [name for name in objects if name not in found]
    return f"it lacks the object {missing[0]!r}" if missing else None


def seek_table_defect(handle, size: int) -> str | None:
    """Check a zstd seekable file's footer and seek table against its size."""
    if size < 4 + 17:
        return f"it is only {size} bytes"
    handle.seek(size - 9)
    footer = handle.read(9)
    frames, descriptor = int.from_bytes(footer[:4], "little"), footer[4]
    if int.from_bytes(footer[5:], "little") != SEEKABLE_MAGIC:
        return f"its {size} bytes end before the file's seek table"
    entry = 12 if descriptor & 0x80 else 8
    table = 8 + frames * entry + 9
    if table > size:
        return "its seek table is cut short"
    handle.seek(size - table)
    header = handle.read(8)
    if (
        int.from_bytes(header[:4], "little") != SEEK_TABLE_MAGIC
        or int.from_bytes(header[4:], "little") != table - 8
    ):
        return "its seek table is damaged"
    entries = handle.read(frames * entry)
    offsets, total = [], 0
    for i in range(frames):
        offsets.append(total)
        total += int.from_bytes(entries[i * entry : i * entry + 4], "little")
    if total + table != size:
        return f"it is {size} bytes, not the {total + table} its seek table lists"
    for offset in offsets:
        handle.seek(offset)
        if handle.read(4) != ZSTD_MAGIC:
            return "a compressed frame is damaged"
    return None
