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


def test_a_sweep_runs_each_change_in_a_child_process_and_summarises_them():
    """The sweep for real, over one option: the base, the option changed, the base again, each a
    child process of bench/stage_speed.py that times its iterations, then the summary line."""
    lines = run("--stage", "1", "--sweep", "--sweep-options", "sdpa", "--no-channels-last")
    *results, summary = lines
    assert [r["sweep"] for r in results] == ["base", "sdpa=False", "base again"]
    base = results[0]["options"]
    assert base["dtype"] == "fp32" and base["sdpa"] and not base["channels_last"]
    assert results[1]["options"] == {**base, "sdpa": False} and results[2]["options"] == base
    for r in results:
        assert all(f"{name}_s" in r for name in PIECES_1) and r["total_s"] > 0
    fastest = min(results, key=lambda r: r["total_s"])
    assert summary["bench"] == "stage_speed_sweep" and summary["runs"] == 3 and summary["failed"] == []
    assert summary["best"] == fastest["options"] and summary["best_run"] == fastest["sweep"]
    assert summary["base_total_s"] == results[0]["total_s"]
    assert summary["base_again_total_s"] == results[2]["total_s"]


@pytest.mark.parametrize(
    ("seconds", "combined"),
    [
        # fp16 and no SDPA both beat the base by over 5 %: they run together, fp16 beating bf16
        (
            {"base": 10.0, "dtype=fp16": 6.0, "dtype=bf16": 8.0, "sdpa=False": 9.0},
            {"dtype": "fp16", "sdpa": False},
        ),
        # only bf16 does (no SDPA's 3 % is noise): nothing to combine
        ({"base": 10.0, "dtype=fp16": 9.8, "dtype=bf16": 7.0, "sdpa=False": 9.7}, None),
    ],
)
def test_the_sweep_combines_the_changes_that_beat_the_base(monkeypatch, capsys, seconds, combined):
    """The sweep's choices, on given timings (each child's figure set by the test, not measured):
    one option changed at a time, the winners together only when two options beat the base by
    ``--min-gain``, the base again last, and the best named in the summary."""
    import argparse

    from bench import stage_speed

    base = {"dtype": "fp32", "sdpa": True}

    def child(options: dict, args) -> dict:
        changed = [name for name in base if options[name] != base[name]]
        if not changed:
            total = seconds["base"]
        elif len(changed) == 1:
            total = seconds[f"{changed[0]}={options[changed[0]]}"]
        else:
            total = 5.0  # the winners together
        return {"options": options, "total_s": total}

    monkeypatch.setattr(stage_speed, "run_in_child", child)
    args = argparse.Namespace(
        sweep_options="dtype,sdpa", dtype="fp32", sdpa=True, channels_last=False, compile=False,
        sequential_views=False, vae_slicing=False, vae_checkpointing=False, encoder="vae",
        min_gain=0.05, stage="1", device="cpu", configs="tiny", results="",
    )  # fmt: skip
    stage_speed.sweep(args)
    *results, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    labels = [r["sweep"] for r in results]
    singles = ["dtype=fp16", "dtype=bf16", "sdpa=False"]
    assert labels == ["base", *singles, *(["combined"] if combined else []), "base again"]
    if combined:
        assert results[4]["options"] == {**results[0]["options"], **combined}
        assert (summary["best_run"], summary["best_total_s"], summary["speedup_over_base"]) == (
            "combined",
            5.0,
            2.0,
        )
    else:
        assert (summary["best_run"], summary["best_total_s"]) == ("dtype=bf16", 7.0)
    assert summary["runs"] == len(results) and summary["base_again_total_s"] == seconds["base"]
