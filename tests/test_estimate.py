"""core.estimate: a run's time and peak memory before any weights load, from the benchmarks' table.

The table's rows are made here the way ``bench/estimate_table.py`` makes them, from lines shaped
like ``bench/stage_speed.py``'s (CPU and CUDA); the estimate's lookup, scaling, nearest-row
fallback and warning are checked against them by hand. The time-left helpers, the device and
precision guesses (no torch), the batch's estimate lines, and that the shipped table is what the
shipped results give are checked too. One models-tier test measures: the estimate from a table of
two miniature runs against the measured peak of a third.
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import estimate_table
from doodle4d.core.config import estimate as est
from doodle4d.core.config.estimate import (
    Estimate,
    RateTracker,
    Table,
    estimate,
    format_bytes,
    format_duration,
    time_left,
)
from doodle4d.core.config.requests import AnimateRequest, GenerateRequest
from doodle4d.core.worker.protocol import Progress
from tests.helpers import ROOT

MIB = 2**20
CPU_OPTIONS = {  # the CPU defaults, as bench/stage_speed.py prints them
    "dtype": "bf16", "sdpa": True, "channels_last": True, "compile": False, "sequential_views": False,
    "vae_slicing": True, "vae_checkpointing": True,
}  # fmt: skip


def bench_line(
    stage: int, total_s: float, peak_mb: float, model_mb: float, device: str = "cpu", **extra
) -> dict:
    """A line as bench/stage_speed.py prints it for one real-size run."""
    line = {
        "bench": "stage_speed", "stage": stage, "models": "SD 2.1-base (random)", "device": device,
        "threads": 2, "size": 512 if stage == 1 else 256, "options": dict(CPU_OPTIONS),
        "model_memory_mb": model_mb, "iterations": 1, "total_s": total_s,
        **({"views": 4} if stage == 1 else {"frames": 24}),
    }  # fmt: skip
    if device == "cpu":
        line["peak_rss_mb"] = peak_mb
    else:
        line["peak_memory_mb"] = peak_mb
    options = extra.pop("options", {})
    line.update(extra)
    line["options"].update(options)
    return line


def table_of(*lines: dict) -> Table:
    rows = estimate_table.rows_of((f"test.jsonl:{i}", line) for i, line in enumerate(lines, 1))
    return Table(tuple(rows))


@pytest.fixture
def bf16_cpu(tmp_path: Path) -> str:
    """A /proc/cpuinfo of a CPU with bf16 in hardware (so precision auto is bf16 on the CPU)."""
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_bf16\n")
    return str(path)


def generate(**stage1) -> GenerateRequest:
    request = GenerateRequest(prompt="a horse")
    for name, value in stage1.items():
        setattr(request.stage1, name, value)
    return request


def animate(frames: int = 24) -> AnimateRequest:
    request = AnimateRequest(motion_prompt="a horse galloping")
    request.stage2.num_frames = frames
    return request


# ------------------------------------------------------------------------------------ the module


def test_the_shipped_table_is_what_the_shipped_results_give(capsys):
    assert estimate_table.main(["--check"]) == 0, capsys.readouterr().out
    table = est.load_table()
    assert {row["stage"] for row in table.rows} == {1, 2}
    assert all(row["work"] > 0 and row["peak_bytes"] > row["model_bytes"] > 0 for row in table.rows)


# ------------------------------------------------------------------------------------- lookup


def test_a_measured_combination_gives_its_own_numbers(bf16_cpu):
    table = table_of(bench_line(1, 33.9, 4585.7, 2265.3))
    found = estimate(generate(top_view_probability=0.0), device="cpu", table=table, cpuinfo=bf16_cpu)
    assert isinstance(found, Estimate) and found.dtype == "bf16" and found.iterations == 4000
    assert found.seconds_per_iteration == 33.9 and found.total_seconds == 33.9 * 4000
    assert found.peak_bytes == int(4585.7 * MIB) and found.source == "test.jsonl:1"
    assert found.summary() == (
        "Stage I: about 1 d 14 h (4000 iterations × 33.9 s), peak memory about 4.5 GiB (cpu, bf16)"
    )


def test_the_top_view_adds_its_share_to_the_time_and_a_whole_view_to_the_peak(bf16_cpu):
    table = table_of(bench_line(1, 40.0, 4000.0, 2000.0))
    found = estimate(generate(), device="cpu", table=table, cpuinfo=bf16_cpu)  # top view p = 0.1
    assert found.seconds_per_iteration == pytest.approx(40.0 * 4.1 / 4)
    assert found.peak_bytes == pytest.approx((2000 + 2000 * 5 / 4) * MIB, rel=1e-9)


def test_frames_between_two_measurements_are_linear_and_beyond_them_proportional(bf16_cpu):
    table = table_of(
        bench_line(2, 20.0, 5000.0, 3000.0, frames=4), bench_line(2, 140.0, 11000.0, 3000.0, frames=24)
    )
    middle = estimate(animate(14), device="cpu", table=table, cpuinfo=bf16_cpu)
    assert middle.seconds_per_iteration == pytest.approx(80.0)
    assert middle.peak_bytes == pytest.approx(8000 * MIB, rel=1e-9)
    assert "between 4 frames at 256² and 24 frames at 256²" in middle.source
    double = estimate(animate(48), device="cpu", table=table, cpuinfo=bf16_cpu)
    assert double.seconds_per_iteration == pytest.approx(280.0)
    assert double.peak_bytes == pytest.approx((3000 + 2 * 8000) * MIB, rel=1e-9)  # models + 2 × the rest
    assert "scaled ×2 from 24 frames at 256²" in double.source
    assert double.total_seconds == pytest.approx(280.0 * 1000)


def test_the_nearest_combination_stands_in_and_says_how_it_differs(bf16_cpu):
    table = table_of(bench_line(2, 139.4, 11051.0, 3317.3))
    request = animate()
    request.low_memory = True  # one view at a time: not measured in this table
    found = estimate(request, device="cpu", table=table, cpuinfo=bf16_cpu)
    assert found.seconds_per_iteration == 139.4
    assert "measured with sequential_views=False" in found.source
    assert found.summary().endswith("(cpu, bf16, rough: measured with other options)")


def test_a_memory_row_of_another_precision_is_scaled_by_the_element_size(tmp_path):
    no_bf16 = tmp_path / "cpuinfo"
    no_bf16.write_text("flags\t: fpu sse avx2\n")
    table = table_of(bench_line(2, 139.4, 11000.0, 3300.0))  # bf16 only
    found = estimate(animate(), device="cpu", table=table, cpuinfo=str(no_bf16))
    assert found.dtype == "fp32" and found.peak_bytes == pytest.approx(22000 * MIB, rel=1e-9)
    assert "×2 for fp32" in found.source and "measured with dtype=bf16" in found.source


def test_the_encoder_is_part_of_the_combination(bf16_cpu):
    vae = bench_line(1, 34.0, 4600.0, 2265.0)
    tiny = bench_line(1, 14.0, 4300.0, 2100.0, options={"encoder": "tiny"})
    table = table_of(vae, tiny)
    request = generate(top_view_probability=0.0)
    request.image.encoder = "tiny"
    found = estimate(request, device="cpu", table=table, cpuinfo=bf16_cpu)
    assert found.seconds_per_iteration == 14.0 and found.peak_bytes == int(4300 * MIB)
    old = dict(vae, options={k: v for k, v in vae["options"].items() if k != "encoder"})  # lines before it
    assert estimate_table.rows_of([("a:1", old)])[0]["options"]["encoder"] == "vae"


def test_the_time_comes_from_the_same_hardware_when_it_was_measured(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("model name\t: AMD EPYC\nflags\t: fpu sse avx2\n")
    fp32 = {"dtype": "fp32"}
    here = bench_line(1, 268.4, 7757.9, 4157.8, hardware="AMD EPYC", options=fp32)
    elsewhere = bench_line(1, 114.2, 7728.8, 4082.4, options=fp32)  # a line without "hardware"
    request = generate(top_view_probability=0.0)
    found = estimate(request, device="cpu", table=table_of(elsewhere, here), cpuinfo=str(info))
    assert found.seconds_per_iteration == 268.4 and "measured with" not in found.source
    other = estimate(request, device="cpu", table=table_of(elsewhere), cpuinfo=str(info))
    assert other.seconds_per_iteration == 114.2 and "(measured with hardware=other hardware)" in other.source
    assert est.hardware("cpu", str(info)) == "AMD EPYC"


def test_a_device_without_measurements_has_no_numbers():
    table = table_of(bench_line(1, 33.9, 4585.7, 2265.3))
    found = estimate(generate(), device="cuda:0", table=table)
    assert found.dtype == "fp16" and found.total_seconds is None and found.peak_bytes is None
    assert found.summary().startswith("Stage I: no estimate for cuda fp16 (not measured yet: run bench/")
    assert estimate(GenerateRequest(mesh="cube.obj"), device="cpu", table=table) is None  # no model


def test_too_little_memory_is_one_sentence(bf16_cpu):
    table = table_of(bench_line(2, 139.4, 11051.0, 3317.3))
    enough = estimate(animate(), device="cpu", device_memory=16 * 2**30, table=table, cpuinfo=bf16_cpu)
    assert enough.warning is None
    short = estimate(animate(), device="cpu", device_memory=8 * 2**30, table=table, cpuinfo=bf16_cpu)
    assert short.warning == (
        "Stage II needs about 10.8 GiB at its peak but this computer has 8.0 GiB free: use fewer "
        "frames, Low Memory or the tiny encoder, or expect it to fail or swap."
    )


# ---------------------------------------------------------------------------------- generator


def test_the_generator_takes_cpu_and_cuda_lines_and_merges_repeats():
    cpu_a = bench_line(1, 30.0, 4000.0, 2000.0, iterations=1)
    cpu_b = bench_line(1, 36.0, 4500.0, 2100.0, iterations=2)
    gpu_defaults = {"dtype": "fp16", "channels_last": False, "vae_slicing": False, "vae_checkpointing": False}
    cuda = bench_line(1, 1.2, 6000.0, 2600.0, device="cuda:0", options=gpu_defaults)
    failed = {**bench_line(2, 1, 1, 1), "error": "aborted: resident set 20497 MB > limit"}
    miniature = bench_line(
        1, 0.1, 500.0, 490.0, models="SD 2.1-base miniature (random; timings not meaningful)"
    )
    sweep_summary = {"bench": "stage_speed_sweep", "stage": 1}
    lines = [
        (f"r.jsonl:{i}", x) for i, x in enumerate([cpu_a, cpu_b, cuda, failed, miniature, sweep_summary])
    ]
    rows = estimate_table.rows_of(lines)
    assert [(r["device"], r["iterations"]) for r in rows] == [("cpu", 3), ("cuda", 1)]
    cpu_row, cuda_row = rows
    assert cpu_row["seconds_per_iteration"] == pytest.approx((30 + 2 * 36) / 3)
    assert cpu_row["peak_bytes"] == int(4500 * MIB) and cpu_row["source"] == "r.jsonl:0 + r.jsonl:1"
    assert cuda_row["peak_bytes"] == int(6000 * MIB) and cuda_row["model_bytes"] == int(2600 * MIB)
    assert cuda_row["work"] == 4 * 512**2
    found = estimate(generate(top_view_probability=0.0), device="cuda", table=Table(tuple(rows)))
    assert found.dtype == "fp16" and found.seconds_per_iteration == 1.2 and found.source == "r.jsonl:2"
    assert len(estimate_table.rows_of(lines, miniatures=True)) == 3


# --------------------------------------------------------------------------- devices, precision


def test_precision_auto_is_what_core_devices_chooses(bf16_cpu, tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("flags\t: fpu sse avx2\n")
    assert est.precision("auto", "cpu", bf16_cpu) == "bf16"
    assert est.precision("auto", "cpu", str(plain)) == "fp32"
    assert est.precision("auto", "cuda") == "fp16" and est.precision("auto", "mps") == "fp32"
    assert est.precision("fp16", "cpu") == "fp16"


def test_the_request_options_are_the_priors_knobs():
    request = animate()
    assert est.request_options(request, "cpu") | {"dtype": "bf16"} == {**CPU_OPTIONS, "encoder": "vae"}
    on_gpu = est.request_options(request, "cuda")
    assert not (on_gpu["channels_last"] or on_gpu["vae_slicing"] or on_gpu["vae_checkpointing"])
    request.low_memory = True
    low = est.request_options(request, "cuda")
    assert low["vae_slicing"] and low["vae_checkpointing"] and low["sequential_views"]
    assert not est.request_options(generate(), "cpu")["sequential_views"]


def test_the_device_is_found_without_torch(monkeypatch):
    monkeypatch.setattr(est, "_nvidia_smi", lambda args: "")
    est._auto_device.cache_clear()
    assert est.device_name("auto") in ("cpu", "mps") and est.device_name("cuda") == "cuda:0"
    monkeypatch.setattr(est, "_nvidia_smi", lambda args: "GPU 0: NVIDIA H100 (UUID: GPU-1)")
    est._auto_device.cache_clear()
    assert est.device_name("auto") == "cuda:0"
    est._auto_device.cache_clear()
    monkeypatch.setattr(est, "_nvidia_smi", lambda args: "81000")
    assert est.available_memory("cuda:0") == 81000 * MIB
    if Path("/proc/meminfo").exists():
        assert est.available_memory("cpu") > 0
    assert est.available_memory("mps") is None


@pytest.mark.slow
def test_the_bf16_check_is_the_one_core_devices_uses(bf16_cpu, tmp_path):
    from doodle4d.core.models import devices

    plain = tmp_path / "plain"
    plain.write_text("flags\t: fpu sse avx2\n")
    assert devices.cpu_has_native_bf16 is est.cpu_has_native_bf16
    assert est.cpu_has_native_bf16(bf16_cpu)
    assert not est.cpu_has_native_bf16(str(plain)) and not est.cpu_has_native_bf16(str(tmp_path / "missing"))


# ---------------------------------------------------------------------------------- time left


def test_time_left_is_the_measured_rate_times_what_is_left():
    assert time_left(10, 100, 50.0) == pytest.approx(450.0)
    assert time_left(30, 100, 40.0, start_iteration=20) == pytest.approx(280.0)  # a resumed run
    assert time_left(0, 100, 5.0) is None and time_left(100, 100, 9.0) == 0.0


def test_the_rate_tracker_starts_at_the_first_event_and_falls_back_on_the_estimate():
    tracker = RateTracker(total=100, seconds_per_iteration=30.0)
    assert tracker.update(1, now=1000.0) == pytest.approx(99 * 30.0)  # nothing measured yet
    assert tracker.update(3, now=1020.0) == pytest.approx(97 * 10.0)  # 2 iterations in 20 s
    assert tracker.update(2, now=1030.0) == pytest.approx(98 * 30.0)  # went back (a restart): anew
    assert RateTracker(total=10).update(4, now=0.0) is None


def test_durations_and_sizes_read_as_people_write_them():
    assert [format_duration(s) for s in (45, 600, 3 * 3600 + 20 * 60, 38 * 3600, 86400)] == [
        "45 s", "10 min", "3 h 20 min", "1 d 14 h", "1 d",
    ]  # fmt: skip
    assert format_bytes(4.5 * 2**30) == "4.5 GiB" and format_bytes(820 * MIB) == "820 MiB"


# ------------------------------------------------------------------------------------- batch


def test_the_batch_shows_the_estimate_of_both_stages_before_anything_loads(capsys, monkeypatch):
    from doodle4d import batch

    monkeypatch.setattr(est, "available_memory", lambda device: 2**30)
    args = batch.parse_args(["--prompt", "a horse", "--encoder", "tiny", "--device", "cpu"])
    generate_dict, animate_dict = batch.requests(batch.PromptEntry("a horse", "", 0), args)
    assert generate_dict["image"]["encoder"] == animate_dict["video"]["encoder"] == "tiny"
    batch.print_estimate(args, [batch.PromptEntry("a horse", "", 0)] * 2)
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("Estimate per prompt, Stage I: about ")
    assert lines[1].startswith("Warning: Stage I needs about ") and lines[1].count(". ") == 0
    assert lines[2].startswith("Estimate per prompt, Stage II: about ")
    assert lines[-1].startswith("Estimate: about ") and lines[-1].endswith(" for 2 prompts")
    assert not any(line.startswith("doodle4d.batch:") for line in lines)  # those report what happened


def test_without_tqdm_the_batch_says_the_time_left_at_the_measured_rate(capsys, monkeypatch):
    from doodle4d import batch

    monkeypatch.setitem(sys.modules, "tqdm", None)  # a stock Blender's Python: no tqdm
    ticks = iter([100.0, 130.0, 160.0])  # an iteration every 30 s
    clock = functools.partial(RateTracker, clock=lambda: next(ticks))
    monkeypatch.setattr(batch.progress, "RateTracker", clock)
    bars = batch.Bars("a-horse")
    for iteration in (1, 2, 3):  # a tenth of the stage each
        bars(Progress("stage1", iteration, 10, 0.5))
    assert capsys.readouterr().err.splitlines() == [
        "Stage I  a-horse: 1/10 loss 0.5",  # nothing measured yet
        "Stage I  a-horse: 2/10 loss 0.5, about 4 min left",  # 8 × 30 s
        "Stage I  a-horse: 3/10 loss 0.5, about 4 min left",  # 7 × 30 s
    ]


# ---------------------------------------------------------------------- measured (miniatures)


@pytest.mark.models
def test_the_estimate_from_two_miniature_runs_is_within_30_percent_of_a_third(tmp_path):
    """bench/stage_speed.py --configs tiny at 2 and 4 frames make the table; the estimate for 3
    frames is checked against a run at 3 frames (the peak resident set of the whole process)."""
    results = tmp_path / "results.jsonl"

    def run(frames: int) -> dict:
        options = ["--configs", "tiny", "--stage", "2", "--size", "64", "--iterations", "1"]
        cmd = [sys.executable, "-m", "bench.stage_speed", *options, "--frames", str(frames)]
        cmd += ["--results", str(results)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.splitlines()[-1])

    run(2), run(4)
    table_file = tmp_path / "table.json"
    assert estimate_table.main(["--results", str(results), "--out", str(table_file), "--miniatures"]) == 0
    measured = run(3)
    request = AnimateRequest(motion_prompt="a horse galloping", precision="fp32")
    request.stage2.num_frames = 3
    request.stage2.camera.width = request.stage2.camera.height = 64
    found = estimate(request, device="cpu", table=est.load_table(table_file))
    assert "between 2 frames at 64² and 4 frames at 64²" in found.source
    assert abs(found.peak_bytes / (measured["peak_rss_mb"] * MIB) - 1) < 0.3
