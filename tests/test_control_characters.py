"""Text with control characters is refused in a request, before any work, naming
the setting and the batch's flag (prompts, negative prompts, model references, the mesh file, the
view template: all of it lands in SVG titles, USD data, glTF names and Blender names), and a
document that brings such text still writes files their own readers accept (every SVG parses as
XML; USD, glTF and sketch.json hold the prompt with U+FFFD in place of each control character)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pygltflib
import pytest

from doodle4d import batch
from doodle4d.core.config.fields import from_dict
from doodle4d.core.config.requests import AnimateRequest, GenerateRequest, build_requests
from doodle4d.core.document.exports import PREVIEW_VIEWS, write_outputs, write_svg
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError

CONTROLS = ["\x00", "\x1b[31m", "\x07", "\x7f", "\x85", "\ud800", "\ufffe", "\n", "\t", "\x0c"]


def strokes(n: int = 3, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 4, 3)) * 0.3 - 0.15).astype(np.float32)  # (N, 4, 3)


# ------------------------------------------------------------------- 7. control characters in text


@pytest.mark.parametrize("char", CONTROLS)
@pytest.mark.parametrize(
    ("keyword", "path"), [("prompt", "generate.prompt"), ("motion_prompt", "animate.motion_prompt")]
)
def test_a_prompt_with_a_control_character_is_refused_naming_it(char, keyword, path):
    with pytest.raises(Doodle4DError) as caught:
        build_requests({}, **{keyword: f"a cat{char} sitting"})
    text = str(caught.value)
    assert path in text and "control character" in text and "\n" not in text, text


@pytest.mark.parametrize(
    ("option", "path"),
    [
        ("negative_prompt", "generate.image.negative_prompt"),
        ("motion_negative_prompt", "animate.video.negative_prompt"),
        ("image_model", "generate.image.model"),
        ("video_model", "animate.video.model"),
        ("tiny_encoder_model", "generate.image.tiny_encoder_model"),
    ],
)
def test_every_text_option_refuses_control_characters(option, path):
    with pytest.raises(Doodle4DError) as caught:
        build_requests({option: "blurry\x00\x1b"})
    assert path in str(caught.value)


@pytest.mark.parametrize(
    ("cls", "data", "path"),
    [
        (GenerateRequest, {"mesh": "part\x00.obj"}, "generate.mesh"),
        (GenerateRequest, {"image": {"view_prompt": "A {view}\x1b{prompt}"}}, "generate.image.view_prompt"),
        (AnimateRequest, {"video": {"negative_prompt": "jumping\x07"}}, "animate.video.negative_prompt"),
    ],
)  # fmt: skip
def test_the_worker_request_refuses_control_characters_in_any_text_field(cls, data, path):
    with pytest.raises(Doodle4DError) as caught:
        from_dict(cls, data, path.split(".")[0]).validate()
    assert path in str(caught.value)


@pytest.mark.parametrize("flag", ["--prompt", "--motion", "--negative-prompt"])
def test_the_batch_refuses_a_control_character_before_work_naming_the_flag(flag, tmp_path, capsys):
    argv = ["--prompt", "a cat", "--out", str(tmp_path / "out")]
    argv += [flag, "a cat\x1b[2J\x00"] if flag != "--prompt" else []
    argv[1] = "a cat\x1b[2J\x00" if flag == "--prompt" else argv[1]
    with pytest.raises(SystemExit):
        batch.parse_args(argv)
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert flag in error and "control character" in error, error
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("char", CONTROLS)
def test_a_document_that_brings_a_control_character_still_writes_files_their_readers_accept(char, tmp_path):
    from pxr import Usd

    points = strokes()
    frames = np.stack([points + 0.01 * k for k in range(4)])
    document = SketchDocument(points, frames, prompt=f"a <cat>{char} & dog", motion_prompt=f"run{char}")
    write_outputs(document, tmp_path)
    prompt, motion = f"a <cat>\ufffd{char[1:]} & dog", f"run\ufffd{char[1:]}"
    for view in PREVIEW_VIEWS:
        title = ET.parse(tmp_path / f"view_{view}.svg").getroot().find("{http://www.w3.org/2000/svg}title")
        assert title.text == f"{prompt} ({view} view)"
    stage = Usd.Stage.Open(str(tmp_path / "sketch.usda"))
    assert stage.GetPrimAtPath("/Sketch").GetCustomDataByKey("doodle4d:prompt") == prompt
    gltf = pygltflib.GLTF2().load(str(tmp_path / "sketch.glb"))
    assert gltf.nodes[0].name == prompt and gltf.animations[0].name == motion
    again = SketchDocument.load(tmp_path / "sketch.json")
    assert again.prompt == prompt and again.motion_prompt == motion
    json.loads((tmp_path / "sketch.json").read_text(encoding="utf-8"))


def test_an_svg_title_keeps_plain_unicode_and_escapes_markup(tmp_path):
    document = SketchDocument(strokes(), prompt="ein Bär <b>&</b> 猫 🐈")
    path = write_svg(document, tmp_path / "front.svg", "front")
    title = ET.parse(path).getroot().find("{http://www.w3.org/2000/svg}title")
    assert title.text == "ein Bär <b>&</b> 猫 🐈 (front view)"
