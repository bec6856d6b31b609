"""bench/search_cost.py's summary: how often each variant of the motion search chose the prompted
kind, per group of sketches and per motion, against the choices Stage II recorded."""

from __future__ import annotations

from bench.search_cost import summarise


def row(name: str, motion: str, seed: int, chosen: str) -> dict:
    """A bench row of the one variant 8:8 (its own _ok left False: the summary reads the choice)."""
    return {
        "object": name,
        "seed": seed,
        "motion": motion,
        "8:8_chose": chosen,
        "8:8_ok": False,
        "8:8_s": 2.0,
    }


def test_the_summary_counts_the_prompted_kind_per_group_and_the_choices_shared_with_stage_two():
    rows = [
        row("teapot", "turning left", 1, "turn z +90"),
        row("teapot", "jumping", 1, "rock y +30"),
        row("chair", "turning left", 1, "shift x -0.25"),
    ]
    shipped = {
        ("teapot", 1, "turning left"): "turn z +45",
        ("teapot", 1, "jumping"): "rock y +30",
        ("chair", 1, "turning left"): "turn z +90",
    }
    lines = {(line["variant"], line["group"]): line for line in summarise(rows, shipped, "16:8")}
    # The kind is read from the choice (a left turn about z, a hop), not from the rows' own _ok.
    assert lines["8:8", "known"] == {
        "variant": "8:8",
        "group": "known",
        "right": 1,
        "runs": 2,
        "turning left": "1/1",
        "jumping": "0/1",
        "mean_s": 2.0,
        "same_as_shipped": 1,
    }
    assert lines["8:8", "unseen"]["right"] == 0 and lines["8:8", "unseen"]["same_as_shipped"] == 0
    assert lines["16:8", "known"]["right"] == 1 and lines["16:8", "known"]["same_as_shipped"] == 2
    assert lines["16:8", "unseen"]["right"] == 1 and "mean_s" not in lines["16:8", "unseen"]
