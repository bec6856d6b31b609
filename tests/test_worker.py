"""The worker process over its real JSON-lines protocol, driven by the add-on's client."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from doodle4d.backend.worker_client import WorkerFailed, WorkerJob, probe_backend
from doodle4d.core.config.fields import to_dict
from doodle4d.core.config.requests import (
    AnimateRequest,
    Stage2Settings,
    VideoSDSettings,
)
from doodle4d.core.document.sketch import SketchDocument
from tests.helpers import generate_request, run_to_end


@pytest.mark.slow
def test_probe():
    info = probe_backend(sys.executable)
    assert info.torch and info.devices[-1] == "cpu" and info.cuda in (False, True)


@pytest.mark.models
def test_generate_streams_progress_then_a_result(tiny_sd_eps):
    job = WorkerJob(sys.executable, generate_request(tiny_sd_eps))
    seen = run_to_end(job)
    kinds = [m.kind for m in seen]
    assert kinds == ["ready", "progress", "progress", "progress", "result", "exit"], kinds
    assert [m.iteration for m in seen if m.kind == "progress"] == [1, 2, 3]
    assert np.asarray(seen[1].control_points).shape == (5, 4, 3)  # the live preview
    document = SketchDocument.from_dict(seen[-2].document)
    assert document.num_strokes == 5 and document.prompt == "a horse" and document.seed == 2
    assert not seen[-2].cancelled and seen[-1].code == 0


@pytest.mark.models
def test_animate_through_the_worker(tiny_sd_eps, tiny_t2v_eps):
    from doodle4d.core.geometry.cameras import CameraSettings

    static = SketchDocument(np.random.default_rng(0).normal(size=(3, 4, 3)) * 0.1, prompt="a cat")
    request = AnimateRequest(
        motion_prompt="a cat jumping",
        device="cpu",
        video=VideoSDSettings(model=str(tiny_t2v_eps)),
        stage2=Stage2Settings(iterations=2, num_frames=4, camera=CameraSettings(width=64, height=64)),
    )
    message = {"type": "animate", "document": static.to_dict(), "request": to_dict(request)}
    seen = run_to_end(WorkerJob(sys.executable, message))
    result = next(m for m in seen if m.kind == "result")
    document = SketchDocument.from_dict(result.document)
    assert document.num_frames == 4 and document.motion_prompt == "a cat jumping"
    assert np.array_equal(document.control_points, static.control_points)


@pytest.mark.models
def test_cancel_mid_run_returns_a_consistent_result(tiny_sd_eps):
    job = WorkerJob(sys.executable, generate_request(tiny_sd_eps, iterations=500))

    def cancel_after_first(message) -> None:
        if message.kind == "progress" and message.iteration == 1:
            job.cancel()

    seen = run_to_end(job, on_message=cancel_after_first)
    result = next(m for m in seen if m.kind == "result")
    assert result.cancelled
    done = [m.iteration for m in seen if m.kind == "progress"]
    assert done[-1] < 10  # stopped within an iteration or two of the request, not at 500
    assert SketchDocument.from_dict(result.document).num_strokes == 5


@pytest.mark.models
def test_killed_worker_is_reported(tiny_sd_eps):
    job = WorkerJob(sys.executable, generate_request(tiny_sd_eps, iterations=500))

    def kill_after_first(message) -> None:
        if message.kind == "progress":
            job.kill()

    seen = run_to_end(job, on_message=kill_after_first)
    assert seen[-1].kind == "exit" and seen[-1].code != 0
    assert not any(m.kind == "result" for m in seen)
    assert "stopped unexpectedly" in job.crash_message(seen[-1].code)


@pytest.mark.models
def test_run_until_done_feeds_the_progress_and_returns_the_result(tiny_sd_eps):
    seen: list = []
    result = WorkerJob(sys.executable, generate_request(tiny_sd_eps)).run_until_done(on_progress=seen.append)
    assert result.kind == "result" and [m.iteration for m in seen] == [1, 2, 3]
    assert SketchDocument.from_dict(result.document).num_strokes == 5


@pytest.mark.slow
def test_run_until_done_raises_the_workers_error_and_stops_it(tmp_path):
    job = WorkerJob(sys.executable, generate_request(tmp_path / "missing-model"))
    with pytest.raises(WorkerFailed, match="does not exist"):
        job.run_until_done()
    assert job.process.poll() is not None


@pytest.mark.slow
def test_errors_come_back_as_one_sentence(tmp_path):
    request = generate_request(tmp_path / "missing-model")
    seen = run_to_end(WorkerJob(sys.executable, request))
    error = next(m for m in seen if m.kind == "error")
    assert "does not exist" in error.message and "\n" not in error.message
    bad = {"type": "generate", "request": {"no_such_setting": 1}}
    error = next(m for m in run_to_end(WorkerJob(sys.executable, bad)) if m.kind == "error")
    assert "Unknown setting 'request.no_such_setting'" in error.message


def test_missing_backend_python_is_a_clear_error(tmp_path):
    import pytest

    with pytest.raises(RuntimeError, match="cannot be started"):
        WorkerJob(str(tmp_path / "no-python"), {"type": "probe"})
