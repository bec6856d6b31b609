"""What the motion search's choice costs and how often it is right, at fewer noise draws and
finalists than Stage II's defaults.

For each object × seed × motion of the toy world's benchmark (the mesh-path sketch of
:mod:`bench.prompt_following`, animated at the toy defaults), Stage II's own search
(:func:`core.optim.motion_search.search_motion`, on the candidates and clips Stage II builds) runs
once per ``--variants`` entry ``DRAWS:FINALISTS`` on the same sketch, one after the other on the
same seeded generator, and each choice is right when it is of the prompted kind (a turn about z
the prompted way, a hop, a rock about y). No Stage II optimisation runs. JSON lines out, one a
case, with each variant's choice, whether it is right and its seconds.

    python -m bench.search_cost --objects teapot,suzanne --seeds 1 --variants 16:8,8:4
    python -m bench.search_cost --summarise bench/results/search_cost_cpu.jsonl \
        --shipped bench/results/prompt_following/stage2_cpu.jsonl --shipped-tree db6b1ce

``--summarise`` prints, per variant and per group (the toy world's sketches, the unseen ones), how
often the choice is of the prompted kind, per motion, and the mean seconds; ``--shipped`` adds the
choices Stage II recorded in a ``bench.prompt_following`` results file (``search_chose``, the rows
of ``--shipped-tree``) as the variant Stage II ran, and counts how often each variant chose the same.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections import defaultdict
from pathlib import Path

import torch

from bench import toy_data
from bench.prompt_following import MOTION_OBJECTS, TOY, _patched, motion_prompt, motion_sketch
from bench.search_contrast import KIND
from doodle4d.core.config.requests import build_requests
from doodle4d.core.optim import motion_search, stage2
from doodle4d.core.optim.pipeline import animate


class _Searched(Exception):
    """Raised by the stand-in search once every variant has chosen: nothing else runs."""


def searches(name: str, seed: int, motion: str, variants: list[tuple[int, int]]) -> dict:
    """Each variant's choice and seconds, keyed ``DRAWS:FINALISTS``."""
    values = {**TOY, "seed": seed}
    _, request = build_requests(values, motion_prompt=motion_prompt(name, motion), given=set(values))
    found: dict = {}

    def every_variant(candidates, clips, rank, _draws, finalists=8):
        for draws, kept in variants:
            start = time.perf_counter()
            chosen, _ = motion_search.search_motion(candidates, clips, rank, draws, finalists=kept)
            found[f"{draws}:{kept}"] = (chosen.name, round(time.perf_counter() - start, 2))
        raise _Searched

    with _patched(stage2, "search_motion", every_variant), contextlib.suppress(_Searched):
        animate(motion_sketch(name, seed), request)
    return found


def summarise(rows: list[dict], shipped: dict[tuple, str], shipped_name: str) -> list[dict]:
    """One line per variant and group: prompted kind chosen (all, per motion), mean seconds, and
    (with ``shipped``) how often the variant chose what Stage II's own search chose."""
    variants = [key[: -len("_ok")] for key in rows[0] if key.endswith("_ok")]
    if shipped:
        variants = [shipped_name, *variants]
    lines = []
    for variant in variants:
        for group in ("known", "unseen"):
            hits: dict[str, list[int]] = defaultdict(lambda: [0, 0])
            seconds, same = [], 0
            for row in rows:
                if (row["object"] in toy_data.UNSEEN) != (group == "unseen"):
                    continue
                case = (row["object"], row["seed"], row["motion"])
                chosen = shipped.get(case) if variant == shipped_name else row[f"{variant}_chose"]
                if chosen is None:
                    continue
                hits[row["motion"]][0] += KIND[row["motion"]] in chosen
                hits[row["motion"]][1] += 1
                same += chosen == shipped.get(case)
                if f"{variant}_s" in row:
                    seconds.append(row[f"{variant}_s"])
            line = {
                "variant": variant,
                "group": group,
                "right": sum(h[0] for h in hits.values()),
                "runs": sum(h[1] for h in hits.values()),
                **{motion: f"{h[0]}/{h[1]}" for motion, h in hits.items()},
            }
            if seconds:
                line["mean_s"] = round(sum(seconds) / len(seconds), 1)
            if shipped:
                line["same_as_shipped"] = same
            lines.append(line)
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default=",".join(MOTION_OBJECTS))
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--motions", default=",".join(m.name for m in toy_data.MOTIONS))
    parser.add_argument("--variants", default="16:8,8:8,8:4,4:4", help="DRAWS:FINALISTS,...")
    parser.add_argument("--summarise", type=Path, help="summarise these rows instead of running")
    parser.add_argument("--shipped", type=Path, help="a prompt_following results file (search_chose)")
    parser.add_argument("--shipped-tree", default="this tree", help="the rows of this tree in --shipped")
    parser.add_argument("--shipped-name", default="16:8", help="what to call its searches")
    args = parser.parse_args()
    if args.summarise:
        rows = [json.loads(line) for line in args.summarise.read_text(encoding="utf-8").splitlines()]
        shipped = {}
        if args.shipped:
            for line in args.shipped.read_text(encoding="utf-8").splitlines():
                row = json.loads(line)
                if row.get("tree") == args.shipped_tree and "search_chose" in row:
                    shipped[(row["object"], row["seed"], row["motion"])] = row["search_chose"]
        for line in summarise(rows, shipped, args.shipped_name):
            print(json.dumps(line))
        return 0
    torch.set_num_threads(1)
    variants = [tuple(int(n) for n in v.split(":")) for v in args.variants.split(",")]
    for name in args.objects.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            for motion in args.motions.split(","):
                row = {"object": name, "seed": seed, "motion": motion}
                for key, (chosen, seconds) in searches(name, seed, motion, variants).items():
                    row |= {f"{key}_chose": chosen, f"{key}_ok": KIND[motion] in chosen, f"{key}_s": seconds}
                print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
