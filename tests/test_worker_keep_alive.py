"""A worker kept alive (``keep_alive``) serves requests in sequence: Sketch Selected Mesh's second run
on an unchanged mesh finds the mesh's lines in the worker's memory (core/mesh/cache.py) and skips
their extraction; the strokes on the lines are shown before the first iteration."""

import sys

import pytest

from doodle4d.backend.worker_client import WorkerJob
from doodle4d.core.config.fields import to_dict
from doodle4d.core.config.requests import build_requests
from doodle4d.core.config.stages import Stage
from doodle4d.core.worker.protocol import Generate

pytestmark = pytest.mark.slow

CUBE = {
    "name": "Cube",
    "vertices": [[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)],
    "faces": [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
              [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
}  # fmt: skip


def mesh_request() -> Generate:
    generate, _ = build_requests({"mesh_iterations": 2, "mesh_strokes": 6, "size": 64, "device": "cpu"})
    return Generate(request=to_dict(generate), mesh=CUBE, keep_alive=True)


def test_a_kept_worker_answers_two_runs_and_the_second_skips_the_line_extraction():
    job = WorkerJob(sys.executable, mesh_request())
    try:
        runs = []
        for run in range(2):
            if run:
                job.send(mesh_request())
            seen = []
            result = job.run_until_done(on_progress=seen.append, timeout=300)
            runs.append((seen, result))
    finally:
        job.process.stdin.close()  # EOF: the worker ends on its own
    assert job.process.wait(timeout=60) == 0
    for seen, result in runs:
        first = seen[0]
        assert (first.stage, first.iteration) == (Stage.STAGE1, 0), first
        assert len(first.control_points) == 6 and not result.cancelled
        assert [p.iteration for p in seen[1:]][-1] == 2
    assert [seen[0].lines_cached for seen, _ in runs] == [False, True]
