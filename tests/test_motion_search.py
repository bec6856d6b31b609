"""Stage II's start chosen by the prior (core/optim/motion_search.py) and the global part's bounds
and gains (core/optim/stage2.py): the candidates, the two-round choice, the clamps, and that the
defaults are the paper's Stage II unless the toy video prior is chosen."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.motion_fit import fit_motion
from doodle4d.core.config import toy_settings
from doodle4d.core.config.requests import Stage2Settings, build_requests
from doodle4d.core.optim.motion_search import Candidate, candidate_motions, search_motion
from doodle4d.core.optim.stage2 import MotionField, rigid_displacement


def sketch(n: int = 6, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 4, 3, generator=gen) * 2 - 1) * 0.3


def test_the_candidates_are_the_motions_of_a_standing_sketch():
    """Still first; every candidate at rest at frame 0; turns about z either way, flips about x and
    y, rocks about every axis, hops up and shifts sideways; no two alike, none sinking down."""
    k, radius = 8, 0.3
    candidates = candidate_motions(k, radius)
    names = [c.name for c in candidates]
    assert names[0] == "still" and len(set(names)) == len(names) == 27
    for c in candidates:
        assert c.params.shape == (k, 7) and torch.all(c.params[0] == 0), c.name
        assert c.params[:, 6].min() > -1e-6, f"{c.name} sinks below the ground"
    by_name = dict(zip(names, candidates, strict=True))
    assert math.isclose(float(by_name["turn z +90"].params[-1, 2]), math.pi / 2, rel_tol=1e-6)
    assert math.isclose(float(by_name["turn z -45"].params[-1, 2]), -math.pi / 4, rel_tol=1e-6)
    assert math.isclose(float(by_name["hop z +0.5"].params[:, 6].max()), 0.5 * radius, rel_tol=0.05)
    assert {"rock x +15", "rock y -30", "rock z +30", "turn x +90", "shift y -0.25"} <= set(names)
    looped = candidate_motions(k, radius, loop=True)
    rock = next(c for c in looped if c.name == "rock y +30").params[:, 1]
    assert abs(float(rock.sum())) < 1e-5, "a looping rock comes back over the clip"


def test_the_search_keeps_the_best_of_round_one_and_chooses_on_round_two():
    """Round one (against the empty prompt) on a quarter of the draws picks the finalists; round
    two (against the negative prompt) on all of them chooses; the record says both."""
    candidates = [Candidate(f"c{i}", torch.full((2, 7), float(i))) for i in range(12)]
    calls = []

    def render(params: torch.Tensor) -> torch.Tensor:
        return params[:1, :1].expand(2, 2, 3, 4, 4)  # a clip that carries the candidate's number

    def rank(clips: torch.Tensor, draws: int, against: str) -> torch.Tensor:
        calls.append((len(clips), draws, against))
        number = clips[:, 0, 0, 0, 0, 0]
        # round one likes small numbers; round two likes 5 best (not among round one's best 8)
        return number if against == "empty" else (number - 3).abs()

    chosen, record = search_motion(candidates, render, rank, draws=16, finalists=8)
    assert calls == [(12, 4, "empty"), (8, 16, "negative")]
    assert chosen.name == "c3" and record["chosen"] == "c3"
    assert set(record["finalists"]) == {f"c{i}" for i in range(8)} and len(record["first_round"]) == 12


def test_the_global_scale_and_translation_stay_within_their_bounds():
    """However far the parameters go, the scale stays within 1 ± max_scale_change (as the
    similarity fit reads it) and each axis of the translation within max_translation radii."""
    static = sketch()
    settings = Stage2Settings(max_scale_change=0.1, max_translation=0.5)
    params = torch.zeros(3, 7)
    params[1, 3], params[2, 3] = 5.0, -5.0  # log scales far beyond the bound
    params[1, 4:], params[2, 4:] = torch.tensor([9.0, -9.0, 9.0]), torch.tensor([0.01, 0.0, 0.0])
    frames = (static + rigid_displacement(static, params, settings)).numpy()
    fit = fit_motion(frames)
    assert 1 / 1.1 - 1e-4 <= fit["scale_min"] and fit["scale_max"] <= 1.1 + 1e-4, fit
    radius = float((static.reshape(-1, 3) - static.reshape(-1, 3).mean(0)).norm(dim=-1).max())
    shift = frames[1].reshape(-1, 3).mean(0) - frames[0].reshape(-1, 3).mean(0)
    assert np.all(np.abs(shift) <= 0.5 * radius + 1e-6), shift
    free = rigid_displacement(static, params, Stage2Settings())  # unbounded: the paper's
    assert float((static + free)[1].reshape(-1, 3).std()) > 10 * float(static.reshape(-1, 3).std())


def test_a_searched_base_is_whole_at_any_alpha_and_the_gains_scale_the_step():
    """With a base motion the field's global part is the base plus α times its own output: at
    α → 0 the frames are the base's, a 90° turn stays 90°. The rotation gain multiplies what the
    global MLP's output turns the sketch by."""
    static = sketch(seed=1)
    settings = Stage2Settings(num_frames=4, hidden=8)
    field = MotionField(static, settings)
    base = next(c for c in candidate_motions(4, 0.3) if c.name == "turn z +90").params
    field.base = base
    frames = field.frames(4, alpha=1e-3, local=0.0).detach().numpy()
    assert abs(fit_motion(frames)["turn_deg"] - 90.0) < 0.5
    params = torch.zeros(4, 7)
    params[:, 2] = torch.linspace(0.0, 0.2, 4)  # the MLP's own z rotation, up to 0.2 rad
    gained = MotionField(static, Stage2Settings(num_frames=4, hidden=8, rotation_gain=3.0))
    turn = fit_motion((static + gained.rigid(params)).detach().numpy())["turn_deg"]
    assert turn == pytest.approx(math.degrees(0.6), abs=0.05)
    plain = fit_motion((static + field.rigid(params)).detach().numpy())["turn_deg"]  # base cleared below
    assert plain == pytest.approx(90.0 + math.degrees(0.2), abs=0.1)  # on top of the base


def test_the_search_is_the_toy_video_priors_not_the_papers():
    """Stage II's defaults are the paper's (no search, no bounds, one learning rate); choosing the
    toy video prior turns the search on with its bounds, and the request records it."""
    paper = Stage2Settings()
    assert not paper.motion_search and paper.max_scale_change == 0 and paper.global_lr == 0
    _, request = build_requests({"video_model": "toy"}, motion_prompt="a cube jumping")
    assert request.stage2.motion_search and request.stage2.max_scale_change == 0.1
    assert toy_settings.VIDEO_PATHS["animate.stage2.motion_search"] is True
