"""The sketch document: JSON round trip, atomic save, and rejection of malformed files."""

import json
import os

import numpy as np
import pytest

from doodle4d.core.document.sketch import FORMAT, VERSION, SketchDocument
from doodle4d.core.errors import Doodle4DError


def make_doc(animated: bool = True) -> SketchDocument:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3, 4, 3))
    frames = points[None] + rng.normal(size=(5, 1, 1, 3)) * 0.1 if animated else None
    return SketchDocument(
        control_points=points,
        frames=frames,
        fps=12,
        prompt="a horse",
        motion_prompt="a horse galloping",
        seed=42,
        settings={"stage1": {"iterations": 4000}},
    )


def test_round_trip(tmp_path):
    doc = make_doc()
    path = doc.save(tmp_path / "sub" / "sketch.json")
    data = json.loads(path.read_text())
    assert data["format"] == FORMAT and data["version"] == VERSION
    back = SketchDocument.load(path)
    assert np.array_equal(back.control_points, doc.control_points)
    assert np.array_equal(back.frames, doc.frames)
    assert (back.fps, back.prompt, back.seed) == (12.0, "a horse", 42)
    assert back.motion_prompt == "a horse galloping"
    assert back.settings == doc.settings
    assert back.num_strokes == 3 and back.num_frames == 5
    static = SketchDocument.from_json(make_doc(animated=False).to_json())
    assert static.frames is None and static.num_frames == 0


def valid() -> dict:
    return make_doc().to_dict()


def with_(**changes) -> str:
    data = valid()
    data.update(changes)
    return json.dumps(data)


MALFORMED = {
    "not json": "{ this is not json",
    "not an object": "[1, 2, 3]",
    "unknown format": with_(format="svg"),
    "no format": json.dumps({k: v for k, v in valid().items() if k != "format"}),
    "future version": with_(version=VERSION + 1),
    "string version": with_(version="1"),
    "wrong shape": with_(control_points=[[[0, 0, 0]] * 3]),
    "ragged": with_(control_points=[[[0, 0, 0]] * 4, [[0, 0]] * 4]),
    "no strokes": with_(control_points=[]),
    "frames mismatch": with_(frames=np.zeros((2, 4, 4, 3)).tolist()),
    "NaN literal": with_(control_points=[[[float("nan"), 0, 0]] * 4]),  # json writes NaN
    "Infinity": with_(control_points=[[[1e400, 0, 0]] * 4]),
    "strings in points": with_(control_points=[[["a", 0, 0]] * 4]),
    "bad fps": with_(fps=0),
    "bad seed": with_(seed=1.5),
    "bad prompt": with_(prompt=3),
    "missing points": json.dumps({k: v for k, v in valid().items() if k != "control_points"}),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_rejects_malformed(tmp_path, name):
    path = tmp_path / "bad.json"
    path.write_text(MALFORMED[name])
    with pytest.raises(Doodle4DError) as info:
        SketchDocument.load(path)
    message = str(info.value)
    assert message and "\n" not in message


def test_missing_and_unreadable_file(tmp_path):
    with pytest.raises(Doodle4DError, match="no sketch file"):
        SketchDocument.load(tmp_path / "missing.json")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(Doodle4DError):
        SketchDocument.load(tmp_path / "binary.json")


def test_constructor_validates():
    with pytest.raises(Doodle4DError, match="NaN"):
        SketchDocument(control_points=np.full((1, 4, 3), np.inf))
    with pytest.raises(Doodle4DError, match="shape"):
        SketchDocument(control_points=np.zeros((4, 3)))


def test_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "sketch.json"
    make_doc().save(path)
    before = path.read_text()

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        make_doc(animated=False).save(path)
    assert path.read_text() == before  # the old file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["sketch.json"]  # no temporary file left
