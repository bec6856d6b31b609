"""An export's size is known before it is built: the animated GLB of a document within the
document's bounds but past what the GLB writer takes is refused in one sentence before any memory
is spent, and the size it computes is the size it writes."""

from __future__ import annotations

import resource

import numpy as np
import pygltflib
import pytest

from doodle4d.core.document.interchange import MAX_GLB_BYTES, glb_bytes, write_glb, write_usd
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError


def document(strokes: int, frames: int) -> SketchDocument:
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.3, 0.3, (strokes, 4, 3))
    moving = None if frames == 1 else np.broadcast_to(points, (frames, strokes, 4, 3)).copy()
    return SketchDocument(points, frames=moving, fps=8)


@pytest.mark.parametrize(("strokes", "frames"), [(16, 1), (16, 24), (300, 7), (2, 2)])
def test_the_glb_size_is_known_before_it_is_built(tmp_path, strokes, frames):
    write_glb(document(strokes, frames), tmp_path / "s.glb")
    blob = pygltflib.GLTF2().load(str(tmp_path / "s.glb")).binary_blob()
    assert len(blob) == glb_bytes(strokes, frames)


def test_the_largest_run_fits_and_a_larger_document_is_refused_before_the_work(tmp_path):
    assert glb_bytes(1024, 240) <= MAX_GLB_BYTES  # MAX_RUN_STROKES × MAX_RUN_FRAMES
    big = document(100_000, 3)  # within the document's bounds: an 810 MiB GLB
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    refusal = r"^The animated GLB of 100,000 strokes × 3 frames would be 810 MiB"
    with pytest.raises(Doodle4DError, match=refusal):
        write_glb(big, tmp_path / "big.glb")
    assert not (tmp_path / "big.glb").exists()
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before  # KiB
    assert grown < 200_000, f"refusing grew the process by {grown} KiB"
    write_usd(big, tmp_path / "big.usdc")  # USD holds every document within its bounds
    assert (tmp_path / "big.usdc").stat().st_size < 50 * 2**20
