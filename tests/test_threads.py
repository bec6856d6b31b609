"""The thread policy (core.models.threads): how many CPU threads a job runs on, decided from given
numbers (no timing), the machine read for real, and the count a job used recorded."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from doodle4d.core.models import threads
from doodle4d.core.models.threads import SMALL_WORK, choose_threads

TINY = 4e7  # a test's tiny model: far too little work for a second thread
TOY_STAGE1 = 1.4e9  # the toy image prior's UNet at its 8 × 8 latents, 4.1 views, both branches
SD21_STAGE1 = 866e6 * 64 * 64 * 4.1 * 2  # SD 2.1-base's UNet at 512² (64² latents)


def test_small_work_beside_a_busy_process_runs_on_one_thread():
    for work in (TINY, TOY_STAGE1):
        choice = choose_threads(setting=0, device_type="cpu", work=work, cores=2, busy=1.0)
        assert choice.threads == 1, work


def test_work_too_small_for_a_second_thread_runs_on_one_even_on_a_quiet_many_core_machine():
    choice = choose_threads(setting=0, device_type="cpu", work=TINY, cores=64, busy=None)
    assert (choice.threads, choice.reason) == (1, "small work")


def test_large_work_on_a_quiet_machine_takes_every_core():
    assert choose_threads(setting=0, device_type="cpu", work=TOY_STAGE1, cores=2, busy=0.05).threads == 2
    assert choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=2, busy=0.05).threads == 2
    assert choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=16, busy=0.3).threads == 16


def test_large_work_takes_only_the_cores_other_processes_leave_free():
    assert choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=2, busy=1.0).threads == 1
    assert choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=16, busy=3.2).threads == 13
    assert choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=4, busy=7.0).threads == 1


def test_the_threshold_lies_below_the_product_s_own_work():
    assert TINY < SMALL_WORK < TOY_STAGE1 < SD21_STAGE1
    below = choose_threads(setting=0, device_type="cpu", work=SMALL_WORK * 0.99, cores=8, busy=0.0)
    above = choose_threads(setting=0, device_type="cpu", work=SMALL_WORK, cores=8, busy=0.0)
    assert (below.threads, above.threads) == (1, 8)


def test_a_threads_setting_wins_over_the_policy_and_the_environment():
    choice = choose_threads(setting=3, device_type="cpu", work=TINY, cores=2, busy=2.0, cap=1)
    assert (choice.threads, choice.reason) == (3, "the threads setting")


def test_omp_num_threads_caps_the_automatic_choice():
    choice = choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=16, busy=0.0, cap=4)
    assert (choice.threads, choice.reason) == (4, "OMP_NUM_THREADS")
    for busy in (0.0, 1.3, 5.0):  # one thread, for the same reason, whatever the machine does
        choice = choose_threads(setting=0, device_type="cpu", work=SD21_STAGE1, cores=2, busy=busy, cap=1)
        assert (choice.threads, choice.reason) == (1, "OMP_NUM_THREADS")


@pytest.mark.parametrize("device_type", ["cuda", "mps"])
def test_a_gpu_job_leaves_the_threads_alone(device_type):
    choice = choose_threads(setting=0, device_type=device_type, work=SD21_STAGE1, cores=8, busy=0.0)
    assert choice.threads is None and choice.record()["count"] is None


def test_the_environment_cap_reads_only_a_positive_integer(monkeypatch):
    for value, cap in (("4", 4), ("0", None), ("two", None), ("", None), (" 2 ", 2)):
        monkeypatch.setenv("OMP_NUM_THREADS", value)
        assert threads.environment_cap() == cap, value
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert threads.environment_cap() is None


@pytest.mark.slow
def test_busy_cores_sees_another_process_spinning_and_not_this_one():
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        import time

        time.sleep(0.3)  # let it start spinning
        assert threads.busy_cores(0.5) >= 0.5
    finally:
        spinner.kill()
        spinner.wait()


def test_applying_the_policy_sets_torch_and_says_what_it_chose(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        choice = threads.apply_thread_policy(0, "cpu", TINY)
        assert torch.get_num_threads() == choice.threads == 1
        assert choice.record() == {
            "count": 1, "reason": "small work", "setting": 0, "cores": threads.usable_cores(), "work": 4e7,
        }  # fmt: skip
        assert threads.apply_thread_policy(2, "cpu", TINY).threads == torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_running_stage_gives_cores_back_when_another_process_starts_and_takes_them_again(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    monkeypatch.setattr(threads, "busy_cores", lambda seconds=0.1: 0.0)  # a quiet machine at the start
    try:
        policy = threads.ThreadPolicy(0, "cpu", SD21_STAGE1)
        assert policy.start().threads == torch.get_num_threads() == 4
        assert policy.follow(1.1) == torch.get_num_threads() == 3  # another process took a core
        assert policy.follow(3.6) == torch.get_num_threads() == 1
        assert policy.follow(0.2) == torch.get_num_threads() == 4  # and left
        assert policy.record()["count"] == 4 and policy.record()["counts_used"] == [1, 3, 4]
    finally:
        torch.set_num_threads(before)


def test_small_work_a_setting_and_a_gpu_do_not_follow_the_machine(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        for setting, device, work, count in (
            (0, "cpu", TINY, 1),
            (2, "cpu", SD21_STAGE1, 2),
            (0, "cuda", SD21_STAGE1, None),
        ):
            policy = threads.ThreadPolicy(setting, device, work)
            assert policy.start().threads == count
            assert policy.follow(5.0) == count
    finally:
        torch.set_num_threads(before)


def test_tick_reads_the_machine_no_more_often_than_its_interval():
    policy = threads.ThreadPolicy(0, "cpu", SD21_STAGE1, interval=3600.0)
    before = torch.get_num_threads()
    try:
        policy.start()
        reading = policy._reading
        policy.tick()
        assert policy._reading is reading  # not read again within the hour
    finally:
        torch.set_num_threads(before)


def test_the_threads_option_reaches_both_requests_and_is_bounded():
    from doodle4d.core.config.requests import build_requests
    from doodle4d.core.errors import Doodle4DError

    generate, animate = build_requests({"threads": 3})
    assert generate.threads == animate.threads == 3
    assert build_requests({})[0].threads == 0
    for bad in (-1, 10**6, 1.5, True):
        with pytest.raises(Doodle4DError, match="threads"):
            build_requests({"threads": bad})
