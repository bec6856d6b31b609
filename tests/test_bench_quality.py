"""bench/quality.py: the prompt file, the variants as request overrides, and one end-to-end run
with tiny random models (SD, text-to-video, CLIP, X-CLIP saved in their real folder layouts and
loaded back through the paths a hub id takes). The tiny models' scores mean nothing; the run checks
the plumbing: every prompt × variant is run, scored, tabled and drawn on the contact sheet."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench import quality
from doodle4d.core.config.requests import build_requests
from doodle4d.core.errors import Doodle4DError
from tests.helpers import ENV, ROOT

SCRIPT = ("-m", "bench.quality")  # run from the repository root, as the docs say


# ------------------------------------------------------------------------------ the prompt file


def test_prompt_lines_comments_motion_prompts_and_unique_slugs():
    text = "# a comment\n\n  a horse | A galloping horse.  \na cat\nA Horse|\n"
    prompts = quality.parse_prompts(text)
    assert [(p.prompt, p.motion, p.slug) for p in prompts] == [
        ("a horse", "A galloping horse.", "a-horse"),
        ("a cat", "a cat", "a-cat"),  # no motion prompt: Stage II animates the prompt
        ("A Horse", "A Horse", "a-horse-2"),
    ]
    for bad in ("a horse | galloping | fast", " | galloping"):
        with pytest.raises(Doodle4DError, match=r"^Line 2 of the prompt file is not 'prompt' or"):
            quality.parse_prompts(f"a cat\n{bad}\n")
    with pytest.raises(Doodle4DError, match="holds no prompts"):
        quality.parse_prompts("# only a comment\n")


def test_the_default_prompt_set_starts_with_the_papers_subjects_and_has_livesketchs_captions():
    prompts = quality.read_prompts(quality.DEFAULT_PROMPTS)
    assert [p.slug for p in prompts[:3]] == ["a-horse", "an-eagle", "a-goldfish"]
    assert len(prompts) == 38 and len({p.slug for p in prompts}) == 38
    assert all(p.motion != p.prompt and p.motion.endswith(".") for p in prompts)
    assert prompts[0].motion == "A galloping horse."


# ----------------------------------------------------------------------------------- variants


def requests():
    return build_requests({}, prompt="a horse", motion_prompt="a horse galloping")


def test_a_variant_sets_dotted_paths_and_option_names_on_the_requests():
    generate, animate = requests()
    variant = quality.Variant(
        "mix",
        {
            "generate.stage1.raster.line_width": 0.02,
            "strokes": 32,  # an option name sets every path of the option
            "animate.stage2.camera": {"orthographic": False, "width": 128},  # only these keys
            "animate.video.augment.crop_scale": [0.5, 1],  # JSON list → the field's tuple
            "animate.video.augment.enabled": False,
            "animate.stage2.lr": 1,  # an int where a float is kept a float
        },
    )
    quality.apply_variant(generate, animate, variant)
    assert generate.stage1.raster.line_width == 0.02 and animate.stage2.raster.line_width != 0.02
    assert generate.stage1.init.num_strokes == 32
    camera = animate.stage2.camera
    assert not camera.orthographic and camera.width == 128 and camera.height == 256
    assert animate.video.augment.crop_scale == (0.5, 1) and not animate.video.augment.enabled
    assert animate.stage2.lr == 1.0 and isinstance(animate.stage2.lr, float)


def test_bad_variant_paths_values_and_names_are_one_sentence_errors():
    cases = [
        (
            {"generate.stage1.raster.stroke_width": 0.01},
            "Variant 'bad' sets 'generate.stage1.raster.stroke_width', which is not a setting: "
            "generate.stage1.raster has line_width,",
        ),
        (
            {"stage1.iterations": 10},
            "neither a dotted path starting with generate. or animate. nor an option",
        ),
        ({"generate.stage1.iterations.value": 10}, "generate.stage1.iterations is a value"),
        ({"animate.video.augment.enabled": "yes"}, "animate.video.augment.enabled takes a bool, not 'yes'"),
        ({"generate.stage1.raster.line_width": -1}, "Variant 'bad': The stroke width must be above 0"),
    ]
    for overrides, message in cases:
        generate, animate = requests()
        with pytest.raises(Doodle4DError) as caught:
            quality.apply_variant(generate, animate, quality.Variant("bad", overrides))
        text = str(caught.value)
        assert message in text and "\n" not in text and text.endswith("."), text
    with pytest.raises(Doodle4DError, match="Two variants of the variants are named 'a'"):
        quality.parse_variants([{"name": "a"}, {"name": "a", "set": {}}])
    with pytest.raises(Doodle4DError, match="must be a folder name"):
        quality.parse_variants([{"name": "a/b"}])
    with pytest.raises(Doodle4DError, match="unknown key 'sets'"):
        quality.parse_variants([{"name": "a", "sets": {}}])
    with pytest.raises(Doodle4DError, match="There is no variant 'thick'; the variants are default, thin"):
        quality.select_variants(quality.read_variants(None), "default,thick")


def test_default_variants_apply_and_those_of_stage_ii_share_the_default_stage_i(tmp_path):
    variants = quality.read_variants(None)
    names = ["default", "thin", "no-augment", "perspective", "strokes-32", "tiny-encoder"]
    assert [v.name for v in variants] == names
    prompts = quality.parse_prompts("a horse | a horse galloping\n")
    jobs = quality.plan(prompts, variants, {"iterations": 5}, tmp_path, motion=True)
    keys = {job.variant.name: job.stage1_key for job in jobs}
    assert keys["no-augment"] == keys["perspective"] == keys["default"]
    assert len({keys["default"], keys["thin"], keys["strokes-32"], keys["tiny-encoder"]}) == 4
    assert len({job.run_key for job in jobs}) == 6 and all(j.generate.stage1.iterations == 5 for j in jobs)
    assert [j.folder for j in jobs][:2] == [tmp_path / "default" / "a-horse", tmp_path / "thin" / "a-horse"]
    picked = quality.select_variants(variants, "perspective,default")
    assert [v.name for v in picked] == ["perspective", "default"]


def test_resume_takes_finished_runs_and_stage_i_results_made_with_the_same_requests(tmp_path):
    from doodle4d.core.config.fields import to_dict
    from doodle4d.core.document.sketch import SketchDocument

    prompts = quality.parse_prompts("a horse | a horse galloping\na cat\na dog\na fish\n")
    (variant,) = quality.read_variants(None)[:1]
    jobs = quality.plan(prompts, [variant], {"iterations": 5}, tmp_path, motion=True)
    points = np.zeros((2, 4, 3))
    frames = np.zeros((3, 2, 4, 3))

    def save(job, generate, animate=None):
        settings = {**to_dict(generate), "device": "cuda"}  # the device a run resolved may differ
        if animate is not None:
            settings["motion"] = {**to_dict(animate), "device": "cuda"}
        document = SketchDocument(points, frames if animate is not None else None, settings=settings)
        job.folder.mkdir(parents=True)
        document.save(job.folder / "sketch.json")

    horse, cat, dog, fish = jobs
    save(horse, horse.generate, horse.animate)  # finished
    other_motion = quality.build_requests({"motion_iterations": 7}, motion_prompt="a cat")[1]
    save(cat, cat.generate, other_motion)  # its Stage I only
    save(dog, dog.generate)  # the static sketch a run saved before its Stage II
    save(fish, horse.generate, horse.animate)  # another prompt's: not taken
    assert quality.resume(jobs) == (1, 2)
    assert horse.document is not None and horse.static is not None and horse.stage1_from == "resumed"
    assert cat.document is None and cat.static is not None and dog.static is not None
    assert fish.static is None and fish.document is None


def test_contact_sheet_cells_are_the_views_and_the_motion_drawn_first_blue_last_black():
    from doodle4d.core.document.sketch import SketchDocument

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.25, 0.25, (4, 4, 3))
    lift = np.linspace(0, 0.2, 4)[:, None, None, None] * np.array([0.0, 0.0, 1.0])  # up, seen by both views
    moving = SketchDocument(control_points=points, frames=points[None] + lift)
    views = quality.sheet_views(motion=True)
    assert views == ["front", "left", "right", "back", "front motion", "side motion"]
    pictures = np.stack(quality.render_cells(moving, views, 48)).astype(int)  # (6, 48, 48, 3)
    assert pictures.shape == (6, 48, 48, 3)
    assert (pictures[:4].min(axis=(1, 2, 3)) < 100).all()  # strokes in every static view
    assert (np.abs(pictures[:4, ..., 0] - pictures[:4, ..., 2]) <= 1).all()  # black on white
    for motion in pictures[4:]:
        blue = motion[..., 2] - motion[..., 0] > 60
        assert blue.sum() > 20 and (motion.max(-1) < 100).sum() > 20  # the first frames blue, the last black
    still = SketchDocument(control_points=points, frames=np.repeat(points[None], 4, axis=0))
    assert (np.stack(quality.render_cells(still, views[4:], 48))[..., 2] < 250).any()
    static_only = quality.render_cells(SketchDocument(control_points=points), views, 48)
    assert (static_only[4] == 255).all()  # no frames: a blank motion cell


# ------------------------------------------------------------------------- end to end, tiny models


def tiny_arguments(sd: Path, t2v: Path, clip: Path, xclip: Path, out: Path, cell: int) -> list[str]:
    """The options of a quick run: tiny models, 64 px, a few iterations, 4 frames."""
    return [
        "--image-model", str(sd), "--video-model", str(t2v), "--clip", str(clip), "--xclip", str(xclip),
        "--size", "64", "--motion-size", "64", "--frames", "4", "--iters", "3", "--motion-iters", "2",
        "--eval-size", "64", "--sheet-cell", str(cell), "--device", "cpu", "--out", str(out), "--quiet",
    ]  # fmt: skip


def cells(sheet: np.ndarray, prompts: int, groups: int, views: int, cell: int) -> np.ndarray:
    """The sheet's cells as (prompts, groups, views, cell, cell, 3)."""
    out = np.empty((prompts, groups, views, cell, cell, 3), dtype=sheet.dtype)
    for p in range(prompts):
        y = quality.HEADER_HEIGHT + p * cell
        for g in range(groups):
            for v in range(views):
                x = quality.LABEL_WIDTH + g * (views * cell + quality.GROUP_GAP) + v * cell
                out[p, g, v] = sheet[y : y + cell, x : x + cell]
    return out


@pytest.mark.models
@pytest.mark.slow
def test_two_prompts_two_variants_end_to_end(tmp_path, tiny_sd_eps, tiny_t2v_eps, tiny_clip, tiny_xclip):
    from PIL import Image

    variants = tmp_path / "variants.json"
    wide = {"stroke_width": 0.03, "animate.stage2.camera.orthographic": False}
    variants.write_text(json.dumps([{"name": "base", "set": {}}, {"name": "wide", "set": wide}]))
    out, cell = tmp_path / "out", 64
    args = tiny_arguments(tiny_sd_eps, tiny_t2v_eps, tiny_clip, tiny_xclip, out, cell)
    done = subprocess.run(
        [sys.executable, *SCRIPT, "--limit", "2", "--variants", str(variants), *args],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    (line,) = done.stdout.strip().splitlines()
    summary = json.loads(line)
    assert (
        summary["bench"] == "quality" and summary["prompts"] == 2 and summary["variants"] == ["base", "wide"]
    )
    assert summary["runs"] == 4 and summary["stage1_runs"] == 4 and summary["stage2_runs"] == 4
    for name in ("base", "wide"):
        mean = summary["mean"][name]
        assert all(math.isfinite(mean[m]) for m in ("clip_t2i", "clip_i2i", "xclip")), mean
        assert mean["vlm_total"] is None  # no --vlm
        for slug in ("a-horse", "an-eagle"):
            assert {"sketch.json", "motion_front.gif", "views.png"} <= {
                p.name for p in (out / name / slug).iterdir()
            }
        assert (out / name / "metrics.csv").is_file() and (out / name / "metrics.md").is_file()

    with (out / "quality.csv").open(newline="") as handle:
        table = list(csv.DictReader(handle))
    assert tuple(table[0]) == quality.COLUMNS
    assert sorted((r["variant"], r["slug"]) for r in table) == [
        ("base", "a-horse"), ("base", "an-eagle"), ("wide", "a-horse"), ("wide", "an-eagle"),
    ]  # fmt: skip
    for row in table:
        assert all(
            math.isfinite(float(row[m])) for m in ("clip_t2i", "clip_i2i", "xclip", "stage1_s", "stage2_s")
        )
        assert row["vlm_total"] == "" and row["stage1_from"] == ""
    assert table[0]["motion_prompt"] == "A galloping horse."
    md = (out / "quality.md").read_text().splitlines()
    assert md[0] == "## Mean per variant" and md[2].startswith(
        "| variant | what | sets | clip_t2i | clip_i2i | xclip |"
    )
    assert "vlm_total" not in md[2]  # metric columns no row has are left out of the Markdown
    assert sum(line.startswith(("| base |", "| wide |")) for line in md) == 2 + 4  # means, then every run

    views = summary["sheet_views"]
    assert views == ["front", "left", "right", "back", "front motion", "side motion"]
    # Other Stage II settings over the same folder with --resume: every Stage I is kept.
    again = [*args[: args.index("--motion-iters") + 1], "3", *args[args.index("--motion-iters") + 2 :]]
    done = subprocess.run(
        [sys.executable, *SCRIPT, "--limit", "2", "--variants", str(variants), "--resume", *again],
        capture_output=True, text=True, timeout=300, cwd=ROOT, env=ENV,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    resumed = json.loads(done.stdout)
    assert resumed["resumed"] == 0 and resumed["resumed_stage1"] == 4
    assert resumed["stage1_runs"] == 0 and resumed["stage2_runs"] == 4
    for name in ("base", "wide"):  # the same static sketches, scored again
        assert resumed["mean"][name]["clip_t2i"] == pytest.approx(summary["mean"][name]["clip_t2i"], abs=1e-6)
    with (out / "quality.csv").open(newline="") as handle:
        assert {row["stage1_from"] for row in csv.DictReader(handle)} == {"resumed"}

    with Image.open(out / "sheet.png") as image:
        sheet = np.asarray(image.convert("RGB"))
        size = image.size
    assert size == (quality.LABEL_WIDTH + 2 * 6 * cell + quality.GROUP_GAP, quality.HEADER_HEIGHT + 2 * cell)
    grid = cells(sheet, 2, 2, 6, cell).astype(int)
    inner = grid[..., 2:-2, 2:-2, :]  # inside the cell's border
    assert (inner.reshape(2, 2, 6, -1).min(-1) < 160).all()  # every cell holds strokes, none is blank
    # Same seed, same initial strokes: after 3 iterations the two prompts' sketches differ a little.
    assert (np.abs(inner[0] - inner[1]).reshape(2, 6, -1).max(-1) > 0).all()
    assert (np.abs(inner[:, 0] - inner[:, 1]).reshape(2, 6, -1).max(-1) > 64).all()  # so do the variants
    assert (np.abs(inner[:, :, 0] - inner[:, :, 1]).reshape(2, 2, -1).max(-1) > 64).all()  # front ≠ left
