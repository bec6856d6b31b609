"""Stage II runs on whatever ``doodle4d`` the interpreter imports: the part of
``bench.prompt_following --baseline REV`` that runs inside another commit's tree.

    python bench/motion_driver.py JOBS.json OUT_FOLDER

``JOBS.json`` lists ``{"points": "static.npy", "motion_prompt": "...", "seed": 0, "name": "..."}``;
each job's sketch (N, 4, 3) is animated on the toy priors with that commit's defaults, one CPU
thread, and its frames are written as ``OUT_FOLDER/<name>.npy`` with the seconds it took in
``OUT_FOLDER/<name>.json``. Only the request builder and ``animate`` of the package are used, so a
commit with the same two entry points can be run."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    from doodle4d.core.config.requests import build_requests
    from doodle4d.core.document.sketch import SketchDocument
    from doodle4d.core.optim.pipeline import animate

    jobs = json.loads(Path(argv[0]).read_text(encoding="utf-8"))
    out = Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for job in jobs:
        values = {"image_model": "toy", "video_model": "toy", "threads": 1, "seed": job["seed"]}
        _, request = build_requests(values, motion_prompt=job["motion_prompt"], given=set(values))
        static = SketchDocument(control_points=np.load(job["points"]), seed=job["seed"])
        start = time.perf_counter()
        document, _ = animate(static, request)
        seconds = time.perf_counter() - start
        np.save(out / f"{job['name']}.npy", np.asarray(document.frames, dtype=np.float32))
        (out / f"{job['name']}.json").write_text(json.dumps({"seconds": round(seconds, 2)}), encoding="utf-8")
        print(job["name"], round(seconds, 1), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
