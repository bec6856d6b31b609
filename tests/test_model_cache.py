"""The models a job keeps for the next (core/models/cache.py): handed down as an argument, one model
per loader, the last; off, it loads each time and keeps nothing. No torch, no models."""

from __future__ import annotations

from doodle4d.core.models.cache import ModelCache, load_with


def counting_loader():
    calls = []

    def load(ref, device, dtype, allow_pickle=False, *, config=None):
        calls.append((ref, config))
        return object()

    return load, calls


def test_a_second_load_with_the_same_arguments_returns_the_kept_model():
    load, calls = counting_loader()
    cache = ModelCache()
    first = cache.load(load, "sd", "cpu", "float32", False, config=None)
    assert cache.load(load, "sd", "cpu", "float32", False, config=None) is first
    assert (len(calls), cache.loads) == (1, 1)


def test_each_loader_keeps_only_its_last_model():
    load, calls = counting_loader()
    other, _ = counting_loader()
    cache = ModelCache()
    horse = cache.load(load, "a", "cpu", "float32")
    kept_elsewhere = cache.load(other, "a", "cpu", "float32")
    cache.load(load, "b", "cpu", "float32")
    assert cache.load(load, "a", "cpu", "float32") is not horse  # "b" replaced it
    assert cache.load(other, "a", "cpu", "float32") is kept_elsewhere
    assert len(calls) == 3 and cache.loads == 4


def test_turned_off_it_loads_every_time_and_lets_go_of_what_it_kept():
    load, calls = counting_loader()
    cache = ModelCache()
    cache.load(load, "sd", "cpu", "float32")
    cache.use(False)
    assert cache.kept == {}
    cache.load(load, "sd", "cpu", "float32")
    cache.load(load, "sd", "cpu", "float32")
    assert len(calls) == 3 and cache.kept == {}


def test_without_a_cache_a_job_loads_afresh():
    load, calls = counting_loader()
    assert load_with(None, load, "sd", "cpu", "float32") is not load_with(None, load, "sd", "cpu", "float32")
    assert len(calls) == 2
