"""One validation for requests, documents, meshes and the worker's messages: every bad input is
one sentence that names what is wrong (its classes: unbounded sizes, hostile JSON, damaged
documents, wrong input used silently, raw messages from the worker). The batch's own classes are
in tests/test_batch_robust.py; damaged documents in Blender in tests/test_damaged_documents.py."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from doodle4d.core.config.fields import from_dict, to_dict
from doodle4d.core.config.limits import MAX_SEED
from doodle4d.core.config.requests import AnimateRequest, GenerateRequest, build_requests
from doodle4d.core.document.sketch import MAX_DOCUMENT_STROKES, MAX_FRAME_STROKES, SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.files import atomic_path, parse_json, write_atomic
from doodle4d.core.geometry.initialization import strokes_from_array
from doodle4d.core.mesh.loading import MAX_MESH_FACES, load_mesh, mesh_from_arrays
from doodle4d.core.worker.service import main as worker_main
from tests.helpers import ROOT


def one_sentence(exc: BaseException) -> str:
    text = str(exc)
    assert text and "\n" not in text and "Traceback" not in text, text
    assert len(text) < 400, text
    assert text.endswith("."), text
    return text


def refused(fn, *needles: str) -> str:
    with pytest.raises(Doodle4DError) as caught:
        fn()
    text = one_sentence(caught.value)
    for needle in needles:
        assert needle in text, text
    return text


def document_dict(**changes) -> dict:
    data = SketchDocument(np.zeros((2, 4, 3)) + 0.1, prompt="a cat").to_dict()
    data.update(changes)
    return data


# ----------------------------------------------------------------------------- 4. no bounds


@pytest.mark.parametrize(
    ("option", "value", "limit"),
    [
        ("strokes", 100_000, "1024"),
        ("frames", 100_000, "240"),
        ("iterations", 10**7, "100000"),
        ("motion_iterations", 10**6, "100000"),
        ("size", 100_000, "4096"),
        ("motion_size", 5000, "1024"),
        ("sds_resolution", 10**5, "4096"),
        ("mesh_strokes", 5000, "1024"),
        ("mesh_iterations", 10**6, "100000"),
        ("stroke_width", 3.0, "0.5"),
        ("seed", 10**23, str(MAX_SEED)),
    ],
)
def test_every_size_an_option_sets_is_bounded_and_the_message_names_the_limit(option, value, limit):
    refused(lambda: build_requests({option: value}), limit, "at most")


def test_the_worker_path_bounds_the_same_sizes():
    cases = [
        ({"stage1": {"iterations": 10**9}}, "generate.stage1.iterations"),
        ({"stage1": {"init": {"num_strokes": 50_000}}}, "generate.stage1.init.num_strokes"),
        ({"stage1": {"camera": {"width": 50_000}}}, "at most 4096 pixels"),
        ({"prompt": "x" * 5000}, "1000 characters"),
    ]
    for data, needle in cases:
        refused(lambda data=data: from_dict(GenerateRequest, data, "generate").validate(), needle)
    refused(
        lambda: from_dict(AnimateRequest, {"stage2": {"num_frames": 100_000}}, "animate").validate(),
        "animate.stage2.num_frames",
        "240",
    )
    refused(
        lambda: from_dict(AnimateRequest, {"stage2": {"camera": {"width": 2048}}}, "animate").validate(),
        "1024 pixels",
    )


def test_a_document_too_large_to_build_is_refused_before_blender_sees_it(tmp_path):
    refused(
        lambda: SketchDocument(np.zeros((MAX_DOCUMENT_STROKES + 1, 4, 3))),
        f"{MAX_DOCUMENT_STROKES:,} strokes",
    )
    frames = MAX_FRAME_STROKES // 1000 + 1
    refused(
        lambda: SketchDocument(np.zeros((1000, 4, 3)), frames=np.zeros((frames, 1000, 4, 3))),
        "strokes in all frames",
    )
    refused(lambda: SketchDocument(np.full((1, 4, 3), 1e300)), "from the origin")
    for fps in (1e-300, 1e9, float("nan"), True):
        refused(lambda fps=fps: SketchDocument(np.zeros((1, 4, 3)), fps=fps), "fps")
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as handle:  # sparse: takes no disk
        handle.truncate((1 << 30) + 1)
    refused(lambda: SketchDocument.load(huge), "at most 1,073,741,824")


def test_a_mesh_too_large_is_refused_with_its_limit(tmp_path):
    faces = np.zeros((MAX_MESH_FACES + 1, 3), dtype=np.int64)
    refused(lambda: mesh_from_arrays(np.zeros((3, 3)), faces), f"{MAX_MESH_FACES:,} are read")
    big = tmp_path / "scan.obj"
    with open(big, "wb") as handle:
        handle.truncate((1 << 30) + 1)
    refused(lambda: load_mesh(big), "decimate")
    refused(lambda: strokes_from_array(np.zeros((5000, 4, 3))), "at most 1024")


# ----------------------------------------------------------------------------- 5. hostile JSON


HOSTILE = {
    "deep arrays": "[" * 100_000,
    "deep objects": '{"a":' * 100_000,
    "a 5000-digit integer": '{"format": "doodle4d.sketch", "version": ' + "9" * 5000 + "}",
    "NaN": '{"control_points": [[[NaN, 0, 0]]]}',
    "-Infinity": "[-Infinity]",
    "cut short": '{"format": "doodle4d.sketch", "control_po',
    "not JSON at all": "\x00\x01PK",
}


@pytest.mark.parametrize("text", HOSTILE.values(), ids=HOSTILE.keys())
def test_hostile_json_is_one_sentence_in_the_shared_reader_and_the_sketch_loader(text, tmp_path):
    refused(lambda: parse_json(text, "This file"), "This file")
    refused(lambda: SketchDocument.from_json(text), "sketch")
    path = tmp_path / "sketch.json"
    path.write_text(text, encoding="utf-8")
    refused(lambda: SketchDocument.load(path), "sketch")


def test_a_document_that_is_json_but_not_a_sketch_is_one_sentence():
    cases = [
        (document_dict(control_points=[[[0, 0]]]), "shape"),
        (document_dict(control_points=[[[0, 0, 0]] * 4, [[0, 0, 0]] * 3]), "regular array"),
        (document_dict(control_points="strokes"), "control_points"),
        (document_dict(frames=[[[[0, 0, 0]] * 4] * 3]), "same strokes"),
        (document_dict(seed=10**30), "seed"),
        (document_dict(seed=1.5), "seed"),
        (document_dict(prompt=None), "prompt"),
        (document_dict(prompt=["a", "cat"]), "prompt"),
        (document_dict(history={"stage1": {"loss": ["low"]}}), "history"),
        (document_dict(version="1"), "version"),
    ]
    for data, needle in cases:
        refused(lambda data=data: SketchDocument.from_dict(json.loads(json.dumps(data))), needle)


# ------------------------------------------------------- 8. wrong input used silently (core)


def test_wrongly_typed_recorded_settings_are_refused_at_load_naming_the_field():
    cases = [
        ({"stage1": 5}, "settings.stage1 must be an object"),
        ({"stage1": {"camera": {"width": "x"}}}, "stage1.camera.width must be an integer"),
        ({"stage1": {"raster": {"line_width": "thin"}}}, "stage1.raster.line_width must be a number"),
        ({"stage1": {"raster": {"line_width": 1e300}}}, "at most 0.5"),
        ({"stage1": {"views": "front"}}, "stage1.views must be a list"),
        ({"motion": []}, "settings.motion must be an object"),
        ({"motion": {"stage2": {"camera": {"height": 0}}}}, "positive"),
        ({"motion": {"stage2": {"fps": "fast"}}}, "stage2.fps must be a number"),
        ({"mesh_frame": {"center": "x", "scale": 1}}, "mesh_frame"),
        ({"mesh_frame": {"center": [0, 0, 1e308], "scale": 1e308}}, "mesh_frame"),
        ({"mesh_frame": {"center": [0, 0, 0], "scale": 0}}, "mesh_frame"),
        ("fast", "settings must be an object"),
    ]
    for settings, needle in cases:
        refused(lambda s=settings: SketchDocument.from_dict(document_dict(settings=s)), needle)
    # What a run records loads back, and keys this version does not read are kept as they were.
    generate, _ = build_requests({})
    recorded = {**to_dict(generate), "device": "cuda:0", "future_key": [1, 2]}
    document = SketchDocument.from_dict(document_dict(settings=recorded))
    assert document.settings["future_key"] == [1, 2] and document.settings["device"] == "cuda:0"


def test_requests_refuse_null_wrong_types_and_non_finite_numbers_naming_the_field():
    cases = [
        ({"prompt": None}, "generate.prompt must be text, not None"),
        ({"prompt": 42}, "generate.prompt must be text"),
        ({"seed": 1e400}, "generate.seed must be an integer, not inf"),
        ({"seed": "3"}, "generate.seed must be an integer"),
        ({"seed": True}, "generate.seed must be an integer"),
        ({"seed": -1}, "at least 0"),
        ({"image": {"guidance_scale": math.nan}}, "generate.image.guidance_scale must be a finite number"),
        ({"image": {"guidance_scale": "high"}}, "generate.image.guidance_scale must be a number"),
        ({"low_memory": "yes"}, "generate.low_memory must be true or false"),
        ({"device": "gpu"}, "must be one of auto, cpu, cuda, mps"),
        ({"stage1": {"camera": {"target": [0, 0]}}}, "must hold 3 values"),
        ({"stage1": []}, "generate.stage1 must be an object"),
    ]
    for data, needle in cases:
        refused(lambda data=data: from_dict(GenerateRequest, data, "generate").validate(), needle)
    for value in (math.nan, math.inf):
        refused(lambda v=value: build_requests({"guidance_scale": v}), "finite number")
        refused(lambda v=value: build_requests({"stroke_width": v}), "finite number")


def test_a_mesh_whose_numbers_collapse_or_overflow_is_refused_not_sketched(tmp_path):
    box = trimesh.creation.box()
    refused(lambda: mesh_from_arrays(box.vertices * 1e308, box.faces), "from the origin")
    refused(lambda: mesh_from_arrays(box.vertices * 1e-12, box.faces), "too small to sketch")
    refused(lambda: mesh_from_arrays(box.vertices + 1e7, box.faces), "from the origin")
    refused(lambda: mesh_from_arrays(box.vertices, box.faces + 0.5), "whole-number")
    path = tmp_path / "huge.obj"
    lines = [f"v {x * 1e308:.17g} {y * 1e308:.17g} {z * 1e308:.17g}" for x, y, z in box.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    path.write_text("\n".join(lines) + "\n")
    refused(lambda: load_mesh(path), "from the origin")
    path.write_text("\n".join(["v 1 1 1", "v 1 1 1", "v 1 1 1", "f 1 2 3"]) + "\n")
    refused(lambda: load_mesh(path))


# --------------------------------------------------- 9. the worker's messages for wrong types


def worker_replies(*lines: str) -> list[dict]:
    stdin, stdout = io.StringIO("".join(line + "\n" for line in lines)), io.StringIO()
    worker_main(stdin=stdin, stdout=stdout)
    return [json.loads(line) for line in stdout.getvalue().splitlines()]


def worker_error(message: dict | str) -> str:
    line = message if isinstance(message, str) else json.dumps(message)
    replies = worker_replies(line)
    assert replies[-1]["type"] == "error", replies
    return one_sentence(Doodle4DError(replies[-1]["message"]))


def test_wrong_typed_request_fields_come_back_from_the_worker_as_one_sentence_naming_them():
    mesh_request = to_dict(GenerateRequest())
    cases = [
        ({"type": "generate", "request": {"prompt": 5}}, "request.prompt must be text"),
        ({"type": "generate", "request": {"prompt": None}}, "request.prompt must be text"),
        ({"type": "generate", "request": {"stage1": {"iterations": "many"}}}, "request.stage1.iterations"),
        ({"type": "generate", "request": "a horse"}, "must be an object"),
        ({"type": "generate", "request": {}, "checkpoint": 5}, "'checkpoint' must be text"),
        ({"type": "generate", "request": {}, "init_points": "abc"}, "'init_points' must be a list"),
        ({"type": "pipeline", "generate": mesh_request, "animate": "move"}, "'animate' must be an object"),
        ({"type": "pipeline", "generate": mesh_request, "outputs": 3}, "'outputs' must be text"),
        ({"type": "animate", "document": [1, 2], "request": {}}, "not a 4-Doodle sketch"),
        ({"type": 5}, "does not know the request 5"),
        ({"type": "generate", "request": {}, "mesh": {"vertices": 1, "faces": 2}}, "Mesh vertices"),
        ({"type": "generate", "request": {"seed": 10**23}}, "at most"),
    ]
    for message, needle in cases:
        text = worker_error(message)
        assert needle in text, (message, text)
        assert "AttributeError" not in text and "TypeError" not in text, text


@pytest.mark.parametrize("text", [HOSTILE["deep arrays"], HOSTILE["a 5000-digit integer"], "[1, 2]", ""])
def test_a_hostile_first_line_still_gets_an_error_line_from_the_worker(text):
    replies = worker_replies(text)
    assert [r["type"] for r in replies] == ["error"], replies
    one_sentence(Doodle4DError(replies[0]["message"]))


def test_a_hostile_line_after_the_request_does_not_kill_the_cancel_watcher():
    from doodle4d.core.optim.loop import CancelToken
    from doodle4d.core.worker.service import _watch_for_cancel

    token = CancelToken()
    stream = io.StringIO(HOSTILE["deep arrays"] + "\n" + "9" * 5000 + '\n{"type": "cancel"}\n' + "{}\n")
    _watch_for_cancel(stream, token)
    assert token.cancelled and stream.readline() == "{}\n"  # stopped at the cancel, not at the end


@pytest.mark.slow
def test_the_worker_process_answers_hostile_input_on_stdout_and_only_there():
    """Through a real process: stdout carries exactly one error line, no traceback anywhere."""
    for line in (HOSTILE["deep objects"], '{"type": "generate", "request": {"prompt": 7}}'):
        result = subprocess.run(
            [sys.executable, "-m", "doodle4d.core.worker"],
            input=line + "\n",
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        replies = [json.loads(x) for x in result.stdout.splitlines()]
        assert replies[-1]["type"] == "error" and result.returncode in (1, 2), result
        assert "Traceback" not in result.stderr, result.stderr[-2000:]
        one_sentence(Doodle4DError(replies[-1]["message"]))


# --------------------------------------------------------------------- 11. file permissions


def test_every_file_written_atomically_gets_the_permissions_open_would_give(tmp_path):
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a.json", "{}")
        with atomic_path(tmp_path / "b.png") as tmp:
            tmp.write_bytes(b"x")
        plain = tmp_path / "c.txt"
        plain.write_text("x")
        os.umask(0o077)
        write_atomic(tmp_path / "d.json", "{}")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == {"a.json": 0o644, "b.png": 0o644, "c.txt": 0o644, "d.json": 0o600}, modes


def test_validation_messages_survive_values_too_long_to_print():
    text = refused(lambda: build_requests({"seed": 10**5000}), "digits")
    assert len(text) < 300


@pytest.mark.parametrize(
    ("path", "words"),
    [("", "No file name was given to write to"), ("   ", "No file name was given to write to"),
     (".", "is a folder, not a file"), ("{tmp}", "is a folder, not a file"), ("{tmp}/new/", "is a folder"),
     ("{tmp}/sub", "is a folder")],
)  # fmt: skip
def test_a_path_that_names_no_file_is_one_sentence_and_nothing_is_written(tmp_path, monkeypatch, path, words):
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(Doodle4DError, match=words):
        write_atomic(path.format(tmp=tmp_path), "{}")
    with pytest.raises(Doodle4DError, match=words):
        SketchDocument(np.zeros((1, 4, 3))).save(path.format(tmp=tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no temporary file left, none renamed
