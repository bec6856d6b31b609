"""bench/stage_speed.py's own path (model building, the timed iteration, the sweep's bookkeeping),
run on miniature networks so it takes seconds. The timings themselves are not checked: benchmarks
measure, tests do not time."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.helpers import ROOT

pytestmark = [pytest.mark.models]

SCRIPT = ("-m", "bench.stage_speed")  # run from the repository root, as the docs say
PIECES_1 = ("render", "encode", "unet", "vae_backward", "render_backward", "step")
PIECES_2 = ("motion", *PIECES_1, "motion_backward")


def run(*args: str) -> list[dict]:
    done = subprocess.run(
        [sys.executable, *SCRIPT, "--configs", "tiny", "--size", "64", "--iterations", "1", *args],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return [json.loads(line) for line in done.stdout.splitlines()]


def test_stage2_run_reports_every_piece_with_every_memory_option():
    options = ("--sequential-views", "--vae-checkpointing")  # channels-last: auto, on for the CPU
    (line,) = run("--stage", "2", "--frames", "2", *options)
    assert line["options"]["channels_last"] and line["options"]["sequential_views"]
    pieces = [line[f"{name}_s"] for name in PIECES_2]
    assert all(p >= 0 for p in pieces)
    assert abs(sum(pieces) - line["total_s"]) < 1e-2
    assert 0 < line["own_code_share"] < 1 and abs(line["own_code_share"] + line["network_share"] - 1) < 1e-3
    assert line["peak_memory_mb"] >= 0 and line["frames"] == 2 and "miniature" in line["models"]


def test_sweep_changes_one_option_at_a_time_and_names_the_fastest():
    lines = run("--stage", "1", "--sweep", "--sweep-options", "dtype,sdpa", "--no-channels-last")
    *results, summary = lines
    base = results[0]["options"]
    assert results[0]["sweep"] == "base" and base["dtype"] == "fp32"
    assert base["sdpa"] and not base["channels_last"]
    singles = [r for r in results if r["sweep"] not in ("base", "combined", "base again")]
    assert [r["sweep"] for r in singles] == ["dtype=fp16", "dtype=bf16", "sdpa=False"]
    for r in singles:
        changed = [k for k in base if r["options"][k] != base[k]]
        assert len(changed) == 1 and r["sweep"].startswith(changed[0] + "=")
        assert all(f"{name}_s" in r for name in PIECES_1)
    ran = [r for r in results if "total_s" in r]
    fastest = min(ran, key=lambda r: r["total_s"])
    assert summary["bench"] == "stage_speed_sweep" and summary["runs"] == len(results)
    assert summary["best"] == fastest["options"] and summary["best_run"] == fastest["sweep"]
    assert summary["best_total_s"] == fastest["total_s"] and summary["base_total_s"] == results[0]["total_s"]
    assert results[-1]["sweep"] == "base again" and results[-1]["options"] == base
    assert summary["base_again_total_s"] == results[-1]["total_s"]
    base_s = results[0]["total_s"]
    threshold = base_s * (1 - summary["min_gain"])
    beat_base = {r["sweep"].split("=")[0] for r in singles if r.get("total_s", base_s) < threshold}
    combined = [r for r in results if r["sweep"] == "combined"]
    assert len(combined) == (1 if len(beat_base) > 1 else 0)  # the winners together, when there are two
    for r in combined:
        assert {k for k in base if r["options"][k] != base[k]} == beat_base
