"""The batch on Ray (``doodle4d.batch --ray``): prompts per minute with 1 and with 2 Ray workers on this
machine, and what Ray costs against the local batch for one prompt.

It builds the tiny random models the tests use (tests/tiny_models.py, tests/tiny_video_model.py),
starts a local Ray cluster (``ray.init(num_cpus=WORKERS)``, as a head started with ``ray start``),
and times whole batch runs as a user starts them, each a fresh ``doodle4d.batch`` process, from the
command to its exit (Python start, joining the cluster, the workers' start and model loading, the
prompts, the files written and verified):

- ``throughput``: PROMPTS prompts joined to the cluster with ``--ray-workers 1`` and ``2``:
  seconds, prompts per minute, and each prompt's own seconds (from summary.json);
- ``overhead``: one prompt by the local batch, on the running cluster (``--ray ADDRESS``), and with
  ``--ray`` alone (the batch starts and stops a Ray of its own): seconds, and the difference to
  the local batch.

Every line also holds ``load_before`` (the 1-minute load average) and ``free_cores`` (how many
cores two parallel processes of a fixed loop got, 2.0 on a quiet 2-core machine): the machine is
shared, and 2 workers can only beat 1 by the cores that are free.

One JSON line per case, printed and appended to RESULTS:

    .venv/bin/python -m bench.ray_batch
    .venv/bin/python -m bench.ray_batch --iters 80 --motion-iters 20 --results /tmp/ray.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BATCH = ROOT / "doodle4d_addon" / "batch" / "__main__.py"
RESULTS = ROOT / "bench" / "results" / "ray_batch_cpu.jsonl"
PROMPTS = ("a horse", "a cat", "a dog", "a bird")


def run(args: list[str], cwd: Path) -> tuple[float, dict]:
    """Seconds of one batch process from start to exit, and its summary.json. One torch thread per
    process, as Ray gives a worker of one CPU (OMP_NUM_THREADS=1), so the local batch and a Ray
    worker run a prompt alike and 2 workers use the 2 cores."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, str(BATCH), *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(
            f"doodle4d.batch {' '.join(args)} exited with {done.returncode}:\n{done.stderr[-3000:]}"
        )
    out = cwd / args[args.index("--out") + 1]
    return seconds, json.loads((out / "summary.json").read_text())


def spin(_: int = 0) -> float:
    """Seconds of a fixed pure-Python loop (one core's worth of work, about 2 s here)."""
    start = time.perf_counter()
    total = 0
    for i in range(12_000_000):
        total += i
    return time.perf_counter() - start


def free_cores(workers: int) -> float:
    """How many cores this shared machine gives ``workers`` processes at once: ``workers`` × the
    loop's seconds alone / its seconds in ``workers`` parallel processes (``workers`` when quiet)."""
    from multiprocessing import Pool

    alone = spin()
    with Pool(workers) as pool:
        together = max(pool.map(spin, range(workers)))
    return workers * alone / together


def measure(options: argparse.Namespace, work: Path) -> list[dict]:
    """Every case's JSON line; the models, prompts files and outputs in ``work``."""
    import ray

    from tests.tiny_models import save_tiny_sd
    from tests.tiny_video_model import save_tiny_t2v

    models = ("--image-model", str(save_tiny_sd(work / "sd", "epsilon")), "--video-model",
              str(save_tiny_t2v(work / "t2v")))  # fmt: skip
    sizes = ("--strokes", "16", "--iters", str(options.iters), "--size", "64", "--sds-resolution", "64",
             "--motion-iters", str(options.motion_iters), "--frames", "8", "--motion-size", "64")  # fmt: skip
    (work / "four.txt").write_text("\n".join(PROMPTS) + "\n")
    (work / "one.txt").write_text(PROMPTS[0] + "\n")
    common = {
        "bench": "ray_batch",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{os.cpu_count()}-core CPU",
        "ray": ray.__version__,
        "iters": options.iters,
        "motion_iters": options.motion_iters,
        "load_before": round(os.getloadavg()[0], 2),  # the machine is shared: how busy it was
        "free_cores": round(free_cores(options.workers), 2),  # and what it had left for the workers
    }
    lines = []
    sigterm = signal.getsignal(signal.SIGTERM)
    os.environ["OMP_NUM_THREADS"] = "1"  # the workers this Ray starts inherit it
    ray.init(
        num_cpus=options.workers,
        object_store_memory=200 * 1024**2,
        include_dashboard=False,
        log_to_driver=False,
    )
    signal.signal(signal.SIGTERM, sigterm)
    try:
        address = ray.get_runtime_context().gcs_address
        per_minute = {}
        for workers in range(1, options.workers + 1):
            out = f"four-{workers}"
            args = ["--prompts-file", "four.txt", "--out", out, *models, *sizes, "--ray", address]
            seconds, summary = run([*args, "--ray-workers", str(workers)], work)
            per_minute[workers] = 60 * len(PROMPTS) / seconds
            lines.append({**common, "case": "throughput", "workers": workers, "prompts": len(PROMPTS),
                          "seconds": round(seconds, 2), "prompts_per_minute": round(per_minute[workers], 2),
                          "prompt_seconds": [p["seconds"] for p in summary["prompts"]],
                          "models_loaded": [p["models_loaded"] for p in summary["prompts"]]})  # fmt: skip
        if options.workers > 1:
            ratio = per_minute[options.workers] / per_minute[1]
            lines.append({**common, "case": "speedup", "workers": options.workers, "ratio": round(ratio, 3)})
        one = ["--prompts-file", "one.txt", *models, *sizes]
        local, local_summary = run([*one, "--out", "one-local"], work)
        joined, _ = run([*one, "--out", "one-joined", "--ray", address], work)
    finally:
        ray.shutdown()
    started, _ = run([*one, "--out", "one-started", "--ray"], work)
    lines.append({**common, "case": "overhead", "prompts": 1, "local_seconds": round(local, 2),
                  "local_prompt_seconds": local_summary["prompts"][0]["seconds"],
                  "ray_joined_seconds": round(joined, 2), "ray_started_seconds": round(started, 2),
                  "overhead_joined": round(joined - local, 2),
                  "overhead_started": round(started - local, 2)})  # fmt: skip
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=40, help="Stage I iterations per prompt (default 40)")
    parser.add_argument("--motion-iters", type=int, default=10, help="Stage II iterations (default 10)")
    parser.add_argument("--workers", type=int, default=2, help="the most workers tried (default 2)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    options = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="doodle4d-ray-bench-"))
    try:
        lines = measure(options, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    options.results.parent.mkdir(parents=True, exist_ok=True)
    with open(options.results, "a", encoding="utf-8") as handle:
        for line in lines:
            print(json.dumps(line), flush=True)
            handle.write(json.dumps(line) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
