"""Refine and Complete: Stage I from the artist's own strokes, some of them locked.

Refine optimises the given strokes (their count kept); Complete keeps the locked ones exactly as
given — bit for bit, whatever the guidance, the frame fitted to the strokes and the re-seeding do —
and adds ``new_strokes`` around them."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from doodle4d.core.config.limits import locked_strokes
from doodle4d.core.config.requests import GenerateRequest, SDSettings
from doodle4d.core.config.settings import (
    CameraSettings,
    InitSettings,
    MeshSettings,
    RasterSettings,
    ReseedSettings,
    Stage1Settings,
)
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.initialization import random_strokes, starting_strokes
from doodle4d.core.mesh.loading import mesh_from_arrays
from doodle4d.core.optim.pipeline import generate
from doodle4d.core.optim.stage1 import run_stage1
from doodle4d.core.worker import service as worker
from tests.helpers import batch_in_process


def hand_drawn(count: int, seed: int = 3, scale: float = 2.0, offset=(1.0, -0.5, 0.8)) -> np.ndarray:
    """Strokes as an artist leaves them in a scene: metres across, away from the origin. (N, 4, 3)"""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-1, 1, (count, 1, 3))
    steps = rng.uniform(-0.3, 0.3, (count, 3, 3)).cumsum(1)
    return ((np.concatenate([start, start + steps], 1)) * scale + np.asarray(offset)).astype(np.float32)


def tiny_stage1(iterations: int = 4) -> Stage1Settings:
    return Stage1Settings(
        iterations=iterations,
        lr=5e-3,
        camera=CameraSettings(width=64, height=64),
        raster=RasterSettings(line_width=0.02),
        preview_every=1,
    )


def image_request(model: Path, **changes) -> GenerateRequest:
    image = SDSettings(model=str(model), resolution=64)
    return GenerateRequest(prompt="a horse", image=image, stage1=tiny_stage1(), **changes)


# ---------------------------------------------------------------- the starting strokes (fast tier)


def test_no_given_strokes_is_the_random_init():
    settings = InitSettings(num_strokes=5)
    start, keep = starting_strokes(settings, seed=2)
    assert keep == [] and torch.equal(start, random_strokes(settings, 2))


def test_refine_starts_from_the_given_strokes_and_adds_none():
    given = hand_drawn(6)
    start, keep = starting_strokes(InitSettings(), 0, given, add=8)
    assert keep == [] and start.shape == (6, 4, 3)  # new strokes come with locks only
    assert np.array_equal(start.numpy(), given)


def test_complete_appends_the_new_strokes_after_the_given_ones():
    given = hand_drawn(4)
    start, keep = starting_strokes(InitSettings(), 5, given, locked=[3, 0, 1, 2], add=8)
    assert keep == [0, 1, 2, 3] and start.shape == (12, 4, 3)
    assert np.array_equal(start[:4].numpy(), given)
    assert torch.equal(start[4:], random_strokes(InitSettings(num_strokes=8), 5))


@pytest.mark.parametrize(
    ("locked", "add", "words"),
    [
        ([0, 1, 2, 3], 0, "nothing to optimise"),
        ([4], 2, "Stroke 4 cannot be locked: the sketch has 4 strokes"),
        ([-1], 2, "Stroke -1 cannot be locked"),
        ([1, 1], 2, "named twice"),
        ([True], 2, "by its index"),
        (["0"], 2, "by its index"),
        ([0.0], 2, "by its index"),
        ([0], 1021, "more than the 1024"),
    ],
)
def test_wrong_locks_are_refused_in_one_sentence(locked, add, words):
    with pytest.raises(Doodle4DError, match=words):
        starting_strokes(InitSettings(), 0, hand_drawn(4), locked=locked, add=add)


def test_locks_without_given_strokes_are_refused():
    with pytest.raises(Doodle4DError, match="only when the run starts from given strokes"):
        starting_strokes(InitSettings(), 0, None, locked=[0])
    assert locked_strokes([2, 0], 3) == [0, 2]


# ----------------------------------------------------- Stage I with a weight-free guidance (fast)


class InkGuidance:
    """A guidance whose loss pulls ink towards the top-left: every stroke gets a gradient."""

    def __call__(self, images, views, *, step, total, generator):
        from doodle4d.core.guidance.base import GuidanceOutput

        height, width = images.shape[-2:]
        weight = torch.linspace(1, 0, width).expand(height, width) + torch.linspace(1, 0, height)[:, None]
        loss = (images.mean(1) * weight).mean()
        return GuidanceOutput(loss=loss, terms={"ink": float(loss.detach())})


def test_locked_strokes_get_no_gradient_and_come_out_bit_identical():
    given = random_strokes(InitSettings(num_strokes=6), 1).numpy()
    result = run_stage1(
        InkGuidance(), tiny_stage1(30), seed=4, init_points=given, locked=[1, 4], add_strokes=3
    )
    points = result.control_points
    assert points.shape == (9, 4, 3)
    assert np.array_equal(points[[1, 4]], given[[1, 4]])
    free = [0, 2, 3, 5]
    assert np.abs(points[free] - given[free]).max() > 1e-3  # the unlocked given strokes moved
    new = random_strokes(InitSettings(num_strokes=3), 4).numpy()
    assert np.abs(points[6:] - new).max() > 1e-3  # and the new ones too


BOX = mesh_from_arrays(
    [[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (-0.3, 0.3)],
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
)  # fmt: skip


def mesh_request(**changes) -> GenerateRequest:
    reseed = ReseedSettings(every=10, start=0.0, until=1.0)
    return GenerateRequest(mesh_sketch=MeshSettings(strokes=8, iterations=40, reseed=reseed), **changes)


@pytest.mark.parametrize("keep", [[], [0, 1]])
def test_re_seeding_moves_useless_strokes_unless_they_are_locked(keep):
    from doodle4d.core.config.requests import stage1_settings
    from doodle4d.core.geometry.cameras import canonical_cameras
    from doodle4d.core.guidance.registry import build_guidance
    from doodle4d.core.optim.reseed import reseed_strokes

    request = mesh_request(stage1=tiny_stage1())
    guidance = build_guidance(request, torch.device("cpu"), mesh=BOX)
    settings = stage1_settings(request, has_mesh=True)
    points = torch.as_tensor(hand_drawn(8, scale=0.1, offset=(0, 0, 0)))
    points[:3] += 40.0  # three strokes far out of every view: the most useless to the mesh
    before = points.clone()
    optimizer = torch.optim.Adam([points.requires_grad_()], lr=1e-3)
    cameras = canonical_cameras(list(settings.views), settings.camera)
    moved = reseed_strokes(
        points, optimizer, guidance, cameras, settings, 40, torch.Generator().manual_seed(0), keep=keep
    )
    if keep:
        assert 2 in moved and not set(moved) & set(keep)
        assert torch.equal(points[keep], before[keep])
    else:
        assert {0, 1, 2} <= set(moved)  # what a lock prevents does happen without it


def test_a_mesh_run_from_given_strokes_keeps_the_locked_ones():
    lines = hand_drawn(8, scale=0.1, offset=(0, 0, 0))
    lines[:2] += 40.0
    document, _ = generate(mesh_request(stage1=tiny_stage1()), init_points=lines, locked=[0, 1], mesh=BOX)
    assert document.control_points.shape == (16, 4, 3)
    assert np.array_equal(document.control_points[:2], lines[:2])
    assert not np.array_equal(document.control_points[2:8], lines[2:8])
    assert document.settings["start"] == {"given": 8, "locked": [0, 1], "added": 8}


# ------------------------------------------------------------------------ with a tiny SD model


@pytest.mark.models
def test_complete_with_a_tiny_model_keeps_four_and_adds_eight(tiny_sd_eps: Path):
    given = hand_drawn(4)
    document, cancelled = generate(
        image_request(tiny_sd_eps, new_strokes=8), init_points=given, locked=[0, 1, 2, 3]
    )
    assert not cancelled and document.control_points.shape == (12, 4, 3)
    assert np.array_equal(document.control_points[:4], given)  # bit-identical, in the artist's place
    new = document.control_points[4:]
    # The new strokes live around the given ones: in the frame fitted to them, not at the origin.
    centre = (given.reshape(-1, 3).min(0) + given.reshape(-1, 3).max(0)) / 2
    assert np.linalg.norm(new.reshape(-1, 3).mean(0) - centre) < np.ptp(given.reshape(-1, 3), 0).max()
    assert document.settings["start"] == {"given": 4, "locked": [0, 1, 2, 3], "added": 8}


@pytest.mark.models
def test_refine_with_a_tiny_model_changes_the_strokes_and_keeps_their_count(tiny_sd_eps: Path):
    given = hand_drawn(5)
    document, _ = generate(image_request(tiny_sd_eps), init_points=given)
    points = document.control_points
    assert points.shape == given.shape
    assert np.abs(points - given).max() > 1e-4
    # In the artist's place and size: the frame fitted to the strokes maps the result back.
    assert np.abs(points.mean((0, 1)) - given.mean((0, 1))).max() < 0.5
    assert document.settings["start"] == {"given": 5, "locked": [], "added": 0}


@pytest.mark.models
def test_the_worker_takes_locked_strokes_and_names_a_wrong_lock(tiny_sd_eps: Path):
    given = hand_drawn(3)
    request = image_request(tiny_sd_eps, new_strokes=2)
    from doodle4d.core.config.fields import to_dict

    message = {"type": "generate", "request": to_dict(request), "init_points": given.tolist(), "locked": [2]}
    out = io.StringIO()
    assert worker.main(io.StringIO(json.dumps(message) + "\n"), out) == 0
    result = json.loads(out.getvalue().splitlines()[-1])
    points = np.asarray(result["document"]["control_points"], dtype=np.float32)
    assert points.shape == (5, 4, 3) and np.array_equal(points[2], given[2])
    out = io.StringIO()
    message["locked"] = [7]
    assert worker.main(io.StringIO(json.dumps(message) + "\n"), out) == 1
    error = json.loads(out.getvalue().splitlines()[-1])
    assert error["type"] == "error" and "Stroke 7 cannot be locked" in error["message"]


# ------------------------------------------------------------------------------------ the batch


def write_sketch(path: Path, points: np.ndarray) -> Path:
    from doodle4d.core.document.sketch import SketchDocument

    SketchDocument(control_points=points, prompt="my drawing").save(path)
    return path


@pytest.mark.models
@pytest.mark.blender
@pytest.mark.slow
def test_batch_completes_a_sketch_with_its_locked_strokes_and_resume_knows_the_lock(tmp_path, tiny_sd_eps):
    from doodle4d.core.document.sketch import SketchDocument

    given = hand_drawn(4)
    init = write_sketch(tmp_path / "mine.json", given)
    common = [
        "--prompt", "a horse", "--no-motion", "--out", str(tmp_path / "out"), "--init", str(init),
        "--image-model", str(tiny_sd_eps), "--iters", "2", "--size", "64", "--sds-resolution", "64",
    ]  # fmt: skip
    result = batch_in_process(*common, "--lock", "0,2", "--add", "3", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    document = SketchDocument.load(tmp_path / "out" / "a-horse" / "sketch.json")
    assert document.control_points.shape == (7, 4, 3)
    assert np.array_equal(document.control_points[[0, 2]], given[[0, 2]])
    assert document.settings["start"] == {"given": 4, "locked": [0, 2], "added": 3}
    import hashlib

    source = {"path": str(init.resolve()), "sha256": hashlib.sha256(init.read_bytes()).hexdigest()}
    assert document.settings["source"] == {"init": source}  # what it was made from
    again = batch_in_process(*common, "--lock", "0,2", "--add", "3", "--resume", cwd=tmp_path)
    assert "already done, skipped" in again.stderr
    other = batch_in_process(*common, "--lock", "all", "--add", "3", "--resume", cwd=tmp_path)
    assert other.returncode == 0 and "not done (its done.json is for locked" in other.stderr
    assert SketchDocument.load(tmp_path / "out" / "a-horse" / "sketch.json").settings["start"]["locked"] == [
        0,
        1,
        2,
        3,
    ]


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--lock", "0"], "--lock names strokes of the --init sketch"),
        (["--init", "{init}", "--lock", "9"], "Stroke 9 cannot be locked: the sketch has 4 strokes"),
        (["--init", "{init}", "--lock", "one"], "--lock takes 'all' or stroke indices"),
        (["--init", "{init}", "--lock", "all", "--add", "0"], "nothing to optimise"),
        (
            ["--init", "{init}", "--lock", ",", "--add", "2"],
            "--lock takes 'all' or stroke indices like 0,2,5, not ','",
        ),
        (["--init", "{init}", "--lock", " ", "--add", "2"], "--lock takes 'all' or stroke indices"),
        (["--init", "{init}", "--lock", "0,,2"], "not '0,,2'"),
        (["--init", "{init}", "--lock", "0,"], "not '0,'"),
        (["--init", "{init}", "--lock", "1.5"], "not '1.5'"),
        (["--init", "{init}", "--add", "2"], "--add adds new strokes beside the locked ones; give"),
        (["--add", "3"], "--add adds new strokes beside the locked ones"),
        (["--init", "{missing}"], "missing.json"),
    ],
)
def test_batch_refuses_a_wrong_start_in_one_line(tmp_path, extra, words):
    init = write_sketch(tmp_path / "mine.json", hand_drawn(4))
    extra = [part.format(init=init, missing=tmp_path / "missing.json") for part in extra]
    result = batch_in_process("--prompt", "a horse", "--out", str(tmp_path / "out"), *extra, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert words in lines[-1] and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
