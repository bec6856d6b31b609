"""The paper's metrics for a batch output folder: CLIP (T2I) per view, CLIP (I2I) and X-CLIP per
motion view, and optionally the VLM rubric (see bench/evaluation.py for the formulas).

Writes ``metrics.csv`` and ``metrics.md`` (into ``--out``, default the folder itself) and prints
one JSON line: the mean of every metric, overall and per view.

    python -m bench.eval OUT                                  # CLIP (T2I, I2I) only
    python -m bench.eval OUT --xclip microsoft/xclip-base-patch32 --vlm Qwen/Qwen2-VL-2B-Instruct
    python -m bench.eval OUT --clip /models/clip --text "A {view} view of {prompt}"
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench import evaluation
from doodle4d.core.errors import Doodle4DError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folder", type=Path, help="a batch output folder (<slug>/sketch.json ...)")
    parser.add_argument("--clip", default=evaluation.DEFAULT_CLIP, help="CLIP hub id or local folder")
    parser.add_argument(
        "--xclip", default="", help=f"X-CLIP hub id or folder, e.g. {evaluation.DEFAULT_XCLIP}"
    )
    parser.add_argument("--vlm", default="", help=f"chat VLM hub id or folder, e.g. {evaluation.DEFAULT_VLM}")
    parser.add_argument("--out", type=Path, default=None, help="where the tables go (default: the folder)")
    parser.add_argument("--size", type=int, default=224, help="render size in pixels (default 224)")
    parser.add_argument("--text", default="{prompt}", help="CLIP text per view, with {prompt} and {view}")
    parser.add_argument("--device", default="cpu", help="torch device for the models (default cpu)")
    args = parser.parse_args(argv)
    try:
        import transformers

        transformers.logging.set_verbosity_error()
        evaluation.sketch_files(args.folder)  # fail on a bad folder before loading any model
        clip = evaluation.load_clip(args.clip, args.device)
        xclip = evaluation.load_xclip(args.xclip, args.device) if args.xclip else None
        vlm = evaluation.load_vlm(args.vlm, args.device) if args.vlm else None
        rows = evaluation.evaluate_folder(
            args.folder, clip=clip, xclip=xclip, vlm=vlm, size=args.size, text_template=args.text
        )
        csv_path, md_path = evaluation.write_tables(rows, args.out or args.folder)
    except Doodle4DError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    views = {
        view: evaluation.json_safe(evaluation.means(r for r in rows if r["view"] == view))
        for view in evaluation.EVAL_VIEWS
    }
    summary = {
        "sketches": len({r["slug"] for r in rows}),
        "rows": len(rows),
        "mean": evaluation.json_safe(evaluation.means(rows)),
        "per_view": {k: v for k, v in views.items() if any(r["view"] == k for r in rows)},
        "csv": str(csv_path),
        "md": str(md_path),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
