"""What the test files share: the repository's paths, the Blender Pythons, Blender scripts in a
fresh process, and the headless batch (in process or as a real subprocess) with the check of its
output folders. Fixtures live in ``conftest.py``; everything else a second test file needs is here,
so that no test module imports another."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING
from xml.etree import ElementTree

import pytest

if TYPE_CHECKING:
    from doodle4d.core.document.sketch import SketchDocument

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "tests" / "blender_scripts"
BATCH = ROOT / "doodle4d_addon" / "batch" / "__main__.py"
# Ray starts its workers at nice 15 (RayConfig worker_niceness), so beside the suite's other
# pytest-xdist worker a Ray test's prompts get the CPU only when nothing else wants it; at nice 0 they
# share it. The same work either way, only the share of the cores (a Ray that a batch starts
# inherits this environment; tests/test_ray_batch.py's own cluster sets it too).
RAY_NICENESS = {"RAY_worker_niceness": "0"}
ENV = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", **RAY_NICENESS)
# A mesh run of the batch: no model, no network, about a second of Stage I.
MESH = ("--mesh-strokes", "4", "--mesh-iters", "10", "--size", "64")

# --- Blender as a Python module: 5.0 (this venv) and 4.5 LTS (.venv45, made by .ci/setup.sh) -------
BPY45 = Path(os.environ.get("DOODLE4D_BPY45_PYTHON", ROOT / ".venv45" / "bin" / "python"))
BPY45_HINT = (
    f"no Blender 4.5 module at {BPY45}: run `bash .ci/setup.sh` (it makes .venv45 with bpy 4.5), "
    "or set DOODLE4D_BPY45_PYTHON to a Python that has bpy 4.5"
)
BLENDER_PYTHONS = [
    pytest.param(Path(sys.executable), id="bpy-5.0"),
    pytest.param(BPY45, id="bpy-4.5", marks=pytest.mark.skipif(not BPY45.exists(), reason=BPY45_HINT)),
]


def run_blender_script(
    python: Path | str, script: Path, *args: object, env: dict | None = None, timeout: float = 300
) -> subprocess.CompletedProcess:
    """Run a ``tests/blender_scripts`` script in a fresh process. The script asserts in-process, each
    check with a message, and prints ``OK`` as its last line once every check has passed; a failing
    check shows here as its traceback (the assertion's message) from the script's stderr."""
    result = subprocess.run(
        [str(python), str(script), *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout
    )
    lines = result.stdout.splitlines()
    assert result.returncode == 0 and lines and lines[-1] == "OK", (
        f"{script.name} exited with {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    )
    return result


# --- The headless batch -----------------------------------------------------------------------------
def run_batch(*args: str, cwd: Path, python: Path | str = sys.executable) -> subprocess.CompletedProcess:
    """The batch as a real subprocess: for what needs one (Blender, a clean stdout, a fresh
    interpreter, signals)."""
    return subprocess.run(
        [str(python), str(BATCH), *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=600
    )


def batch_in_process(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``batch.main(args)`` in this process, run from ``cwd``: its exit status and what it wrote.
    argparse's refusal (SystemExit) is its status, 2, as it is for the subprocess."""
    from doodle4d import batch

    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = batch.main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(["doodle4d.batch", *args], code, stdout.getvalue(), stderr.getvalue())


def load_batch(monkeypatch: pytest.MonkeyPatch):
    from doodle4d import batch  # importing the package needs no bpy

    return batch


def said(stderr: str) -> list[str]:
    """The batch's own lines on stderr (the progress bars' lines start otherwise)."""
    return [line for line in stderr.splitlines() if line.startswith("doodle4d.batch:")]


def leftovers(out: Path) -> list[Path]:
    """Hidden partial or old folders (and half-written files) the batch should never leave."""
    return sorted(out.glob(".*.partial")) + sorted(out.glob(".*.old")) + sorted(out.glob("*/*.partial*"))


class Running:
    """The batch as a subprocess whose stderr is read as it comes."""

    def __init__(self, *args: str, cwd: Path) -> None:
        self.stdout = open(cwd / "batch.stdout", "w+")
        self.process = subprocess.Popen(
            [sys.executable, str(BATCH), *args], cwd=cwd, env=ENV, stdout=self.stdout, stderr=subprocess.PIPE
        )
        self.chunks: list[bytes] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        while chunk := os.read(self.process.stderr.fileno(), 65536):
            self.chunks.append(chunk)

    @property
    def stderr(self) -> str:
        return b"".join(self.chunks).decode("utf-8", "replace")

    def wait_for(self, text: str, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.stderr:
            assert self.process.poll() is None, f"the batch ended before {text!r}: {self.stderr[-2000:]}"
            assert time.monotonic() < deadline, f"no {text!r} within {timeout} s: {self.stderr[-2000:]}"
            time.sleep(0.05)

    def finish(self, timeout: float = 120) -> int:
        try:
            code = self.process.wait(timeout)
        finally:
            if self.process.poll() is None:
                self.process.kill()
            self.reader.join(10)
            self.stdout.close()
        return code


def check_blend(folder: Path, objects: tuple[str, ...], step: int) -> None:
    """scene.blend holds ``objects``, the Curve showing sketch.json on frame 1 and, when animated,
    keyed with its frames at 1, 1 + step, ... (tests/blender_scripts/inspect_blend.py checks it);
    scene.abc, read back by Blender's Alembic importer, is the frames too. Both in this process's
    Blender (the bpy module, which the test's ``blender`` marker allows)."""
    import numpy as np

    scripts = [
        (
            SCRIPTS / "inspect_blend.py",
            [folder / "scene.blend", folder / "sketch.json", ",".join(objects), step],
        )
    ]
    if "CURVE" in objects:
        points = np.asarray(json.loads((folder / "sketch.json").read_text())["control_points"]).reshape(-1, 3)
        bound = 1e-5 * float(np.linalg.norm(points.max(0) - points.min(0))) + 1e-6
        scripts.append(
            (SCRIPTS / "alembic_frames.py", [folder / "scene.abc", folder / "sketch.json", 1, step, bound])
        )
    run_blender_scripts_here(*scripts)


def run_blender_scripts_here(*scripts: tuple[Path, list]) -> None:
    """Run ``tests/blender_scripts`` scripts, each ``(script, args)``, one after the other in this
    process's Blender (the bpy module, imported by a test marked ``blender``) with its own argv:
    each opens what it reads (open_mainfile, the empty home file), so they leave nothing behind for
    the next; their checks are asserts with messages."""
    import runpy

    argv = sys.argv
    try:
        for script, args in scripts:
            sys.argv = [str(script), *map(str, args)]
            with contextlib.redirect_stdout(io.StringIO()):
                runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = argv


def check_outputs(
    folder: Path, strokes: int, prompt: str, frames: int = 0, objects: tuple[str, ...] = ("CURVE",)
) -> SketchDocument:
    """Every file of one finished batch folder, each read back by the library that reads it."""
    import numpy as np
    import trimesh
    from PIL import Image
    from pxr import Usd, UsdGeom

    from doodle4d.core.document.interchange import glb_frames
    from doodle4d.core.document.sketch import SketchDocument

    document = SketchDocument.load(folder / "sketch.json")
    assert document.num_frames == frames
    assert document.num_strokes == strokes and document.prompt == prompt
    assert np.isfinite(document.control_points).all()
    with Image.open(folder / "views.png") as image:
        assert image.size == (4 * 256, 256) and image.mode == "RGB"
        assert np.asarray(image).min() < 200  # there are strokes on the white
    check_blend(folder, objects, step=3)  # keys every 3 frames: 8 fps on a 24 fps scene
    assert not list(folder.glob("*.partial*")) and not list(folder.parent.glob(".*.partial"))
    expected = {
        "sketch.json",
        "views.png",
        "loss.png",
        "scene.blend",
        "sketch.glb",
        "sketch.usda",
        "done.json",
    }
    expected |= {f"view_{v}.svg" for v in ("front", "left", "right", "back")}
    if frames:
        expected |= {"motion_front.gif", "motion_side.gif"}
    if "CURVE" in objects:
        expected.add("scene.abc")
    assert {p.name for p in folder.iterdir()} == expected
    for view in ("front", "left", "right", "back"):
        svg = ElementTree.parse(folder / f"view_{view}.svg").getroot()
        paths = svg.findall(".//{http://www.w3.org/2000/svg}path")
        assert len(paths) == strokes and all(
            p.get("d").startswith("M ") and " C " in p.get("d") for p in paths
        )
        animated = svg.findall(".//{http://www.w3.org/2000/svg}animate")
        assert len(animated) == (strokes if frames else 0)
    glb = trimesh.load(folder / "sketch.glb", force="mesh")
    assert len(glb.faces) > 0 and np.isfinite(glb.vertices).all()
    tubes, times = glb_frames(folder / "sketch.glb")  # animated: one frame of tubes per frame
    assert len(tubes) == max(frames, 1) and len(times) == (frames if frames else 0)
    stage = Usd.Stage.Open(str(folder / "sketch.usda"))
    points = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Sketch/Strokes")).GetPointsAttr()
    assert points.GetNumTimeSamples() == frames and len(points.Get()) == 4 * strokes
    marker = json.loads((folder / "done.json").read_text())  # written last: the folder is complete
    assert marker["files"] == {p.name: p.stat().st_size for p in folder.iterdir() if p.name != "done.json"}
    assert marker["sha256"] == {
        name: hashlib.sha256((folder / name).read_bytes()).hexdigest() for name in marker["files"]
    }
    assert (marker["prompt"], marker["seed"]) == (prompt, document.seed)
    stages = {"stage1", "stage2"} if frames else {"stage1"}
    assert set(document.history) == stages and all(document.history[s]["loss"] for s in stages)
    with Image.open(folder / "loss.png") as plot:
        assert plot.size[0] >= 600 and np.asarray(plot.convert("L")).min() < 100
    if frames:
        for name in ("motion_front.gif", "motion_side.gif"):
            with Image.open(folder / name) as gif:
                assert gif.n_frames == frames and gif.size == (256, 256)
    return document


# --- Documents ---------------------------------------------------------------------------------------
def moving_sketch(strokes: int = 16, frames: int = 24) -> SketchDocument:
    """A sketch turning about Z and rising, with one stroke collapsed to a point (no direction)."""
    import numpy as np

    from doodle4d.core.document.sketch import SketchDocument

    rng = np.random.default_rng(3)
    control = rng.uniform(-0.3, 0.3, size=(strokes, 4, 3))
    control[0] = control[0, :1]
    turns = []
    for k in range(frames):
        a = 0.05 * k
        rotation = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        turns.append(control @ rotation.T + [0, 0, 0.01 * k])
    return SketchDocument(
        control, frames=np.stack(turns), fps=8.0, prompt="a horse", motion_prompt="a gallop"
    )


# --- The worker (its JSON-lines protocol, driven by the add-on's client) ----------------------------
def generate_request(model: Path, iterations: int = 3, strokes: int = 5) -> dict:
    """A small Stage I request for the worker: a 64² camera, ``strokes`` strokes, ``iterations``."""
    from doodle4d.core.config.fields import to_dict
    from doodle4d.core.config.requests import GenerateRequest, SDSettings
    from doodle4d.core.config.settings import InitSettings, Stage1Settings
    from doodle4d.core.geometry.cameras import CameraSettings

    request = GenerateRequest(
        prompt="a horse",
        seed=2,
        device="cpu",
        image=SDSettings(model=str(model), resolution=64),
        stage1=Stage1Settings(
            iterations=iterations,
            preview_every=1,
            init=InitSettings(num_strokes=strokes),
            camera=CameraSettings(width=64, height=64),
        ),
    )
    return {"type": "generate", "request": to_dict(request)}


def run_to_end(job, timeout: float = 300, on_message=None) -> list:
    """Every message of a ``WorkerJob`` up to its ``exit``, each passed to ``on_message`` too."""
    seen: list = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for message in job.poll():
            seen.append(message)
            if on_message is not None:
                on_message(message)
            if message.kind == "exit":
                return seen
        time.sleep(0.02)
    job.kill()
    raise AssertionError(f"the worker did not finish: {seen[-3:]}")


@contextlib.contextmanager
def encoded_texts(components):
    """The texts ``components.text_encoder`` encodes inside the block, decoded (CLIP lowercases):
    a forward hook that records each call's token ids."""
    texts: list[str] = []
    hook = components.text_encoder.register_forward_hook(
        lambda module, args, out: texts.append(
            components.tokenizer.decode(args[0][0], skip_special_tokens=True)
        )
    )
    try:
        yield texts
    finally:
        hook.remove()
