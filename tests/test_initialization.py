"""The paper's hierarchical init: sphere of radius 0.2, chained steps in [0.001, 0.01]."""

import numpy as np
import pytest
import torch

from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.initialization import InitSettings, random_strokes, strokes_from_array


def test_shape_and_reproducibility():
    a = random_strokes(InitSettings(), seed=7)
    assert a.shape == (16, 4, 3) and a.dtype == torch.float32
    assert torch.equal(a, random_strokes(InitSettings(), seed=7))
    assert not torch.equal(a, random_strokes(InitSettings(), seed=8))


def test_statistics():
    settings = InitSettings(num_strokes=4000)
    points = random_strokes(settings, seed=0).double()
    start = points[:, 0]
    radius = start.norm(dim=-1)
    assert radius.max() <= 0.2 + 1e-6
    # Uniform in the ball: P(r < 0.2·q) = q³, and the mean is the centre.
    assert abs(float((radius < 0.1).double().mean()) - 0.125) < 0.02
    assert start.mean(0).abs().max() < 0.01
    steps = (points[:, 1:] - points[:, :-1]).norm(dim=-1)
    assert steps.min() >= 0.001 - 1e-6 and steps.max() <= 0.01 + 1e-6
    assert abs(float(steps.mean()) - 0.0055) < 0.0005
    # Step directions have no preferred axis.
    directions = (points[:, 1:] - points[:, :-1]) / steps[..., None]
    assert directions.mean((0, 1)).abs().max() < 0.03


def test_centre_and_count_are_settings():
    points = random_strokes(InitSettings(num_strokes=5, center=(1.0, 2.0, 3.0)), seed=1)
    assert points.shape == (5, 4, 3)
    assert ((points[:, 0] - torch.tensor([1.0, 2.0, 3.0])).norm(dim=-1) <= 0.2 + 1e-6).all()


@pytest.mark.parametrize("n", [0, -3, 2.5])
def test_bad_stroke_count(n):
    with pytest.raises(Doodle4DError, match="strokes"):
        random_strokes(InitSettings(num_strokes=n), seed=0)


def test_from_given_strokes():
    given = np.arange(24, dtype=np.float64).reshape(2, 4, 3)
    points = strokes_from_array(given)
    assert points.shape == (2, 4, 3) and np.allclose(points.numpy(), given)
    with pytest.raises(Doodle4DError, match="shape"):
        strokes_from_array(np.zeros((2, 3, 3)))
    with pytest.raises(Doodle4DError, match="NaN"):
        strokes_from_array(np.full((1, 4, 3), np.nan))
