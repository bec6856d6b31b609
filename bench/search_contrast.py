"""Would the motion search pick the prompted kind more often if it ranked each candidate clip
against the other motions' captions, not only against the empty (and the negative) prompt?

For each object × seed × motion of the toy world's benchmark (the mesh-path sketch of
:mod:`bench.prompt_following`), the search's 27 candidate clips (``core.optim.motion_search``,
rendered as Stage II renders them, at the toy defaults) are scored under each of the four
motions' captions, e = e_caption − e_empty on the same ``--draws`` (t, ε) for every caption
(``VideoSDSGuidance.rank``), and three rules choose a candidate: ``empty`` (the prompt against the
empty prompt alone, the search's first round), ``contrast_mean`` (the prompt's e minus the mean
of the three other captions') and ``contrast_min`` (minus the best other caption's: the prompt
must beat every other motion). A rule is right when its choice is of the prompted kind (a turn
about z the prompted way, a hop, a rock about y). No Stage II optimisation runs; JSON lines out.

    python -m bench.search_contrast --objects teapot,suzanne --seeds 1 --draws 8
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time

import torch

from bench import toy_data
from bench.prompt_following import TOY, _patched, motion_prompt, motion_sketch
from doodle4d.core.config.requests import build_requests
from doodle4d.core.guidance.video import VideoSDSGuidance
from doodle4d.core.optim import stage2
from doodle4d.core.optim.pipeline import animate

KIND = {"turning left": "turn z +", "turning right": "turn z -", "jumping": "hop", "swaying": "rock y"}


class _Scored(Exception):
    """Raised by the stand-in search once it has scored the candidates: nothing else runs."""


def scores(name: str, seed: int, motion: str, draws: int) -> tuple[list[str], dict[str, torch.Tensor]]:
    """The candidates' names and, per motion caption, their e_caption − e_empty (C,)."""
    values = {**TOY, "seed": seed}
    _, request = build_requests(values, motion_prompt=motion_prompt(name, motion), given=set(values))
    plain = dataclasses.replace(request.video, negative_prompt="", perp_neg=0.0)
    guides = {m.name: VideoSDSGuidance(plain, motion_prompt(name, m.name)) for m in toy_data.MOTIONS}
    settings = request.stage2
    t_range = (settings.search_t_min, settings.search_t_max)
    found: dict = {}

    def score_all(candidates, clips, rank, draws_, finalists=8):
        with torch.no_grad():
            batch = torch.stack([clips(c.params) for c in candidates])
            for caption, guide in guides.items():
                generator = torch.Generator().manual_seed(1000 + seed)  # the same draws per caption
                found[caption] = guide.rank(batch, draws, generator, t_range, "negative")
        found["names"] = [c.name for c in candidates]
        raise _Scored

    with _patched(stage2, "search_motion", score_all), contextlib.suppress(_Scored):
        animate(motion_sketch(name, seed), request)
    names = found.pop("names")
    return names, found


def choices(names: list[str], by_caption: dict[str, torch.Tensor], motion: str) -> dict[str, str]:
    own = by_caption[motion]
    others = torch.stack([v for k, v in by_caption.items() if k != motion])
    rules = {"empty": own, "contrast_mean": own - others.mean(0), "contrast_min": own - others.min(0).values}
    return {rule: names[int(torch.argmin(v))] for rule, v in rules.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="teapot,suzanne,beetle,chair,mug")
    parser.add_argument("--seeds", default="1")
    parser.add_argument("--draws", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for name in args.objects.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            for motion in (m.name for m in toy_data.MOTIONS):
                start = time.perf_counter()
                names, by_caption = scores(name, seed, motion, args.draws)
                chosen = choices(names, by_caption, motion)
                row = {"object": name, "seed": seed, "motion": motion, "draws": args.draws}
                row |= {f"{rule}_chose": c for rule, c in chosen.items()}
                row |= {f"{rule}_ok": KIND[motion] in c for rule, c in chosen.items()}
                row["seconds"] = round(time.perf_counter() - start, 1)
                print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
