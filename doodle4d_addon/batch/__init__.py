"""The headless batch: text (or a mesh) → 3D sketch (Stage I) → motion (Stage II) → Blender files.

    .venv/bin/python -m doodle4d.batch --prompt "a horse" --motion "a horse galloping" --out out
    .venv/bin/python -m doodle4d.batch --prompts-file prompts.jsonl --out out
    .venv/bin/python -m doodle4d.batch --mesh cube.obj --out out      # no model, no motion
    blender -b --python doodle4d_addon/batch/__main__.py -- --prompt "a horse" --out out   # as a file

It runs in-process and so needs a Python with torch *and* the ``bpy`` module (the project's
``.venv`` has both). Per prompt it writes, in ``OUT/<folder>/``: ``sketch.json`` (the document,
with frames when animated), ``views.png`` (the four views, depth-coloured), ``motion_front.gif``
and ``motion_side.gif`` (when animated), ``sketch.glb`` and ``sketch.usda`` (animated when the
sketch moves), ``scene.blend`` (a Curve object with the document stored on it and the motion baked
as keyframes), ``scene.abc`` (Blender's Alembic export of that scene) and, last, ``done.json``:
the marker that says the folder is complete (every file was written and read back; their sizes,
the prompt, motion and seed).

Nothing lost, nothing corrupted, every bad input one sentence:

- everything is checked before anything runs (arguments and their bounds, every line of a prompts
  file, the output folder: made and written to); a refusal is one ``doodle4d.batch: error: ...`` line
  (argparse's usage line first for a bad argument) and exit status 2;
- a prompt is written into a fresh hidden ``OUT/.<folder>.partial/`` (links found there are removed,
  never followed), every file is verified (``scene.blend`` reopened), ``done.json`` is written last
  and the folder is renamed into place; ``--resume`` skips only folders whose ``done.json`` matches
  the entry and its files;
- any exception in one prompt is that prompt's one line, ``doodle4d.batch: <folder>: <message>``
  (unexpected ones with their traceback in ``OUT/errors.log``), and the batch goes on; the exit
  status is 1 if any prompt failed;
- SIGINT (Ctrl-C) and SIGTERM stop the batch in one line, leave no partial folder, write
  ``summary.json`` for what finished and exit with 130 and 143.

A prompts file holds one prompt per line, or JSON lines such as
``{"prompt": "a horse", "motion": "a horse galloping", "seed": 3}``; ``#`` starts a comment.

The package's rooms: :mod:`.cli` (the flags and the plan), :mod:`.plan` (entries, folders, resume
records), :mod:`.outputs` (a prompt's folder, its line, summary.json), :mod:`.blend` (scene.blend
and scene.abc: the only bpy), :mod:`.driver` (the loop every runner feeds), the runners
:mod:`.local`, :mod:`.worker` and :mod:`.cluster` (ray imported only there), and :mod:`.relay`.
"""

from __future__ import annotations

from .cli import main, parse_args, print_estimate
from .plan import PromptEntry, folder_names, read_entries, requests
from .progress import Bars

__all__ = [
    "Bars", "PromptEntry", "folder_names", "main", "parse_args", "print_estimate", "read_entries", "requests",
]  # fmt: skip
