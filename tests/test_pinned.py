"""Re-animation around an animator's keys (a document's pinned frames), with a tiny text-to-video
model: the pinned frames come back as the animator set them, the others are optimised; the same
through the worker. A document's pins are checked like the rest of it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from doodle4d.backend.worker_client import WorkerJob
from doodle4d.core.config.fields import to_dict
from doodle4d.core.config.requests import AnimateRequest, Stage2Settings, VideoSDSettings
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import CameraSettings
from doodle4d.core.optim.pipeline import animate
from tests.helpers import batch_in_process, run_to_end

K, N = 6, 3


def edited_document(pinned: list[int]) -> SketchDocument:
    """A sketch with a motion (a slow turn) in which the animator moved the pinned frames up."""
    rng = np.random.default_rng(5)
    static = rng.uniform(-0.2, 0.2, size=(N, 4, 3))
    frames = np.stack([static @ _turn(0.1 * k).T for k in range(K)])
    for k in pinned:
        frames[k] = frames[k] + [0.0, 0.0, 0.05]
    return SketchDocument(
        static, frames=frames, fps=8.0, prompt="a cat", motion_prompt="a cat turning", pinned=pinned
    )


def _turn(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def request(model: Path, frames: int = K) -> AnimateRequest:
    stage2 = Stage2Settings(
        iterations=4, num_frames=frames, warm_start_iterations=30, camera=CameraSettings(width=64, height=64)
    )
    return AnimateRequest(
        motion_prompt="a cat turning", device="cpu", video=VideoSDSettings(model=str(model)), stage2=stage2
    )


@pytest.mark.models
def test_pinned_frames_stay_as_the_animator_set_them_and_the_rest_is_optimised(tiny_t2v_eps):
    document = edited_document(pinned=[0, 3])
    result, cancelled = animate(document, request(tiny_t2v_eps))
    assert not cancelled and result.pinned == [0, 3] and result.num_frames == K
    for k in (0, 3):
        assert np.abs(result.frames[k] - document.frames[k]).max() < 1e-4, k
    free = [k for k in range(K) if k not in (0, 3)]
    change = np.abs(result.frames[free] - document.frames[free]).reshape(len(free), -1).max(1)
    assert (change > 1e-5).all(), change  # optimised: every other frame moved
    assert "pin" in result.history["stage2"] and len(result.history["stage2"]["pin"]) == 4
    # The warm start took the current animation: the free frames stay near it, not near rest.
    rest = np.abs(result.frames[free] - document.control_points).max()
    assert np.abs(result.frames[free] - document.frames[free]).max() < rest


@pytest.mark.models
def test_pins_need_the_same_frames(tiny_t2v_eps):
    with pytest.raises(Doodle4DError, match="same 4 frames"):
        animate(edited_document(pinned=[1]), request(tiny_t2v_eps, frames=4))


@pytest.mark.models
def test_the_worker_keeps_a_documents_pins(tiny_t2v_eps):
    document = edited_document(pinned=[5])
    message = {"type": "animate", "document": document.to_dict(), "request": to_dict(request(tiny_t2v_eps))}
    seen = run_to_end(WorkerJob(sys.executable, message))
    result = SketchDocument.from_dict(next(m for m in seen if m.kind == "result").document)
    assert result.pinned == [5] and np.abs(result.frames[5] - document.frames[5]).max() < 1e-4


def test_a_documents_pins_are_frame_numbers_of_its_motion():
    document = edited_document(pinned=[2])
    assert SketchDocument.from_json(document.to_json()).pinned == [2]
    for pinned, needle in (
        ([6], "pins frame 6"),
        ([-1], "pins frame -1"),
        (["2"], "frame numbers"),
        ([True], "frame numbers"),
    ):
        data = {**document.to_dict(), "pinned": pinned}
        with pytest.raises(Doodle4DError, match=needle):
            SketchDocument.from_dict(data)
    with pytest.raises(Doodle4DError, match="no motion"):
        SketchDocument(document.control_points, pinned=[0])
    assert SketchDocument.from_dict({**document.to_dict(), "pinned": [3, 1, 3]}).pinned == [1, 3]


@pytest.mark.models
@pytest.mark.blender
def test_the_batch_animates_a_document_again_around_its_pins(tmp_path, tiny_t2v_eps):
    document = edited_document(pinned=[2])
    path = document.save(tmp_path / "edited.json")
    out = tmp_path / "out"
    result = batch_in_process(
        "--document", str(path), "--out", str(out), "--video-model", str(tiny_t2v_eps),
        "--motion-iters", "3", "--frames", str(K), "--motion-size", "64", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    again = SketchDocument.load(out / "a-cat" / "sketch.json")
    assert again.pinned == [2] and np.abs(again.frames[2] - document.frames[2]).max() < 1e-4
    assert np.array_equal(again.control_points, document.control_points)
    assert again.motion_prompt == "a cat turning" and (out / "a-cat" / "done.json").is_file()
    for args, needle in (
        (("--document", str(path), "--mesh", "x.obj"), "neither --mesh nor --no-motion"),
        (("--document", str(tmp_path / "missing.json")), "no sketch file"),
        (("--document", str(path), "--frames", "4"), ""),
    ):
        refused = batch_in_process(
            *args, "--out", str(tmp_path / "o2"), "--video-model", str(tiny_t2v_eps), cwd=tmp_path
        )
        lines = [line for line in refused.stderr.splitlines() if line.startswith("doodle4d.batch:")]
        assert refused.returncode in (1, 2) and len(lines) == 1 and needle in lines[0], refused.stderr[-2000:]
        assert "Traceback" not in refused.stderr
