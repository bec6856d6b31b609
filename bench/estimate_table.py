"""Build the estimate table the product reads (``core/config/estimate_table.json``) from benchmark lines.

    python -m bench.estimate_table          # bench/results/stage_speed*.jsonl -> the table
    python -m bench.estimate_table --check  # exit 1 if the shipped table is not what the results give
    python -m bench.estimate_table --results a.jsonl b.jsonl --out /tmp/table.json

Every line ``bench/stage_speed.py`` printed for a real-size run (``"bench": "stage_speed"``, no
``error``; miniature runs only with ``--miniatures``) becomes a row of ``core.config.estimate``:

    stage, device ("cpu", "cuda"), threads, options   the combination measured (bench's "options";
                                                      "encoder" is "vae" in lines older than it)
    hardware                                          the CPU model or GPU name (None in lines
                                                      older than it)
    size, views (Stage I) or frames (Stage II)        the shape, and work = views × frames × size²
                                                      (Stage II: 2 views)
    seconds_per_iteration, iterations                 total_s, the median of its iterations
    peak_bytes, model_bytes                           CPU: peak_rss_mb (the whole process's resident
                                                      set) and model_memory_mb (after the build);
                                                      CUDA: peak_memory_mb (max_memory_allocated)
                                                      and model_memory_mb (memory_allocated)
    source                                            file:line of the measurement

Lines of one machine, model, combination and shape (a sweep's base run and a confirmation) are merged
into one row: seconds are their mean weighted by iterations, the peak is the largest. Rows are
sorted, and the file is written atomically, so the same results always give the same table.
Prints one JSON line: the rows written, per stage and device.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from doodle4d.core.config.estimate import MOTION_VIEW_COUNT, TABLE_PATH
from doodle4d.core.files import write_atomic

ROOT = Path(__file__).resolve().parents[1]

RESULTS = ROOT / "bench" / "results"
ABOUT = (
    "Seconds per iteration and peak memory measured by bench/stage_speed.py with real-size random-weight "
    "networks; made by bench/estimate_table.py, read by core/config/estimate.py. CPU peaks are the whole "
    "process's resident set; CUDA peaks are the allocator's (the driver's context comes on top)."
)
MIB = 2**20


def rows_of(lines: Iterable[tuple[str, dict]], miniatures: bool = False) -> list[dict]:
    """The table's rows from (source, benchmark line) pairs, merged by model, combination and shape."""
    merged: dict[str, dict] = {}
    for source, line in lines:
        row = row_of(source, line, miniatures)
        if row is None:
            continue
        fields = ("stage", "device", "hardware", "models", "options", "size", "views", "frames")
        key = json.dumps({k: row[k] for k in fields})
        if key in merged:
            merged[key] = merge(merged[key], row)
        else:
            merged[key] = row
    return sorted(
        merged.values(), key=lambda r: (r["stage"], r["device"], json.dumps(r["options"]), r["work"])
    )


def row_of(source: str, line: dict, miniatures: bool = False) -> dict | None:
    """One benchmark line as a row, or None for a line that is not a finished stage_speed run."""
    if line.get("bench") != "stage_speed" or "error" in line or "total_s" not in line:
        return None
    models = str(line.get("models", ""))
    if "miniature" in models and not miniatures:
        return None
    device = str(line["device"]).split(":")[0]
    peak_mb = line.get("peak_rss_mb") if device == "cpu" else line.get("peak_memory_mb")
    if peak_mb is None or line.get("model_memory_mb") is None:
        return None
    stage, size = int(line["stage"]), int(line["size"])
    views = int(line.get("views", MOTION_VIEW_COUNT))
    frames = int(line.get("frames", 1))
    work = views * size**2 if stage == 1 else MOTION_VIEW_COUNT * frames * size**2
    return {
        "stage": stage,
        "device": device,
        "threads": line.get("threads"),
        "hardware": line.get("hardware"),
        "models": models,
        "options": {"encoder": "vae", **line["options"]},
        "size": size,
        "views": views if stage == 1 else MOTION_VIEW_COUNT,
        "frames": frames,
        "work": work,
        "seconds_per_iteration": float(line["total_s"]),
        "iterations": int(line.get("iterations", 1)),
        "peak_bytes": int(peak_mb * MIB),
        "model_bytes": int(line["model_memory_mb"] * MIB),
        "source": source,
    }


def merge(a: dict, b: dict) -> dict:
    n = a["iterations"] + b["iterations"]
    seconds = (
        a["seconds_per_iteration"] * a["iterations"] + b["seconds_per_iteration"] * b["iterations"]
    ) / n
    return {
        **a,
        "seconds_per_iteration": round(seconds, 3),
        "iterations": n,
        "peak_bytes": max(a["peak_bytes"], b["peak_bytes"]),
        "model_bytes": max(a["model_bytes"], b["model_bytes"]),
        "source": f"{a['source']} + {b['source']}",
    }


def read_lines(paths: Sequence[Path]) -> list[tuple[str, dict]]:
    """(``file:line``, parsed line) for every JSON line of ``paths``, named relative to the repo."""
    out = []
    for path in paths:
        name = path.resolve().relative_to(ROOT) if path.resolve().is_relative_to(ROOT) else path
        for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if text.startswith("{"):
                out.append((f"{name}:{number}", json.loads(text)))
    return out


def table_text(rows: list[dict], inputs: Sequence[str]) -> str:
    table = {"about": ABOUT, "made_by": "bench/estimate_table.py", "inputs": list(inputs), "rows": rows}
    return json.dumps(table, indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", nargs="*", type=Path, default=None,
                        help="benchmark lines (default: bench/results/stage_speed*.jsonl)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=TABLE_PATH, help="the table to write")
    parser.add_argument("--check", action="store_true", help="compare with --out instead of writing it")
    parser.add_argument("--miniatures", action="store_true", help="keep --configs tiny runs (for tests)")
    args = parser.parse_args(argv)
    paths = args.results if args.results is not None else sorted(RESULTS.glob("stage_speed*.jsonl"))
    lines = read_lines(paths)
    rows = rows_of(lines, args.miniatures)
    inputs = sorted({source.rsplit(":", 1)[0] for source, _ in lines})
    text = table_text(rows, inputs)
    counts: dict[str, int] = {}
    for row in rows:
        counts[f"stage{row['stage']}_{row['device']}"] = (
            counts.get(f"stage{row['stage']}_{row['device']}", 0) + 1
        )
    if args.check:
        same = args.out.exists() and args.out.read_text(encoding="utf-8") == text
        print(json.dumps({"bench": "estimate_table", "check": same, "out": str(args.out), "rows": counts}))
        return 0 if same else 1
    write_atomic(args.out, text)
    print(json.dumps({"bench": "estimate_table", "out": str(args.out), "rows": counts}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
