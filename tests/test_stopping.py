"""A run is stopped when asked, also in the middle of one long iteration: the
toy priors refuse model sizes far beyond the 64 px they were trained at (before any work, naming
the flag), and the batch's signal handling ends the batch within seconds when its main thread is
held by one long computation."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from doodle4d import batch
from doodle4d.batch import driver
from doodle4d.core.config import toy_settings
from doodle4d.core.config.fields import from_dict
from doodle4d.core.config.requests import AnimateRequest, build_requests
from doodle4d.core.errors import Doodle4DError
from tests.helpers import ROOT


def refusal(fn) -> str:
    with pytest.raises(Doodle4DError) as caught:
        fn()
    text = str(caught.value)
    assert "\n" not in text and text.endswith("."), text
    return text


# -------------------------------------------------------- class 16: a size that fits the toy model


@pytest.mark.parametrize("size", [toy_settings.MAX_SIZE + 1, 2048, 4096])
def test_the_toy_image_prior_refuses_a_model_resolution_far_beyond_what_it_was_trained_at(size):
    text = refusal(lambda: build_requests({"image_model": "toy", "sds_resolution": size}))
    assert "generate.image.resolution" in text and "--sds-resolution" in text and "64" in text, text


def test_the_batch_refuses_the_toy_at_2048_before_work_naming_the_flag(tmp_path, capsys):
    with pytest.raises(SystemExit):
        batch.parse_args(["--prompt", "a cat", "--image-model", "toy", "--sds-resolution", "2048",
                          "--out", str(tmp_path / "out")])  # fmt: skip
    assert "--sds-resolution" in capsys.readouterr().err


def test_the_toy_prior_still_takes_sizes_up_to_four_times_its_own_and_real_models_any():
    generate, _ = build_requests({"image_model": "toy", "sds_resolution": toy_settings.MAX_SIZE})
    assert generate.image.resolution == toy_settings.MAX_SIZE
    generate, _ = build_requests({"sds_resolution": 2048})
    assert generate.image.resolution == 2048


def test_the_worker_refuses_the_toy_video_prior_at_a_resolution_it_cannot_use():
    data = {"video": {"model": "toy", "resolution": 1024}}
    text = refusal(lambda: from_dict(AnimateRequest, data, "animate").validate())
    assert "animate.video.resolution" in text, text


# ----------------------------------------------- class 16: a signal inside one long computation

# The batch's own signal handling (doodle4d.driver.Signals), then one C call that holds the
# main thread far longer than the test waits (PBKDF2 releases the GIL, as torch's kernels do).
LONG_CALL = """
import hashlib, sys
from doodle4d.batch.driver import Signals
signals = Signals(wait_s=float(sys.argv[1]))
signals.install()
print("ready", flush=True)
hashlib.pbkdf2_hmac("sha256", b"4-Doodle", b"salt", 2**31 - 1)
print("the long call ended", flush=True)
"""


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_one_long_computation_stops_the_batch_within_its_wait(signum):
    child = subprocess.Popen(
        [sys.executable, "-c", LONG_CALL, "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # inside the long call by now
        sent = time.monotonic()
        child.send_signal(signum)
        out, err = child.communicate(timeout=60)
        waited = time.monotonic() - sent
    finally:
        child.kill()
    assert child.returncode == 128 + signum, (child.returncode, err)
    assert waited < 30, waited  # the call itself runs for hours
    assert "the long call ended" not in out
    line = err.strip().splitlines()[-1]
    assert f"interrupted by {signal.Signals(signum).name}" in line and "--resume" in line, err


def test_a_signal_the_main_thread_takes_in_time_is_raised_in_the_main_thread():
    signals = driver.Signals(wait_s=30)
    signals.install()
    try:
        with pytest.raises(driver.Interrupted):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here, in Python, long before the watcher's wait
    finally:
        signals.restore()
    assert signal.getsignal(signal.SIGTERM) is not signals.handle
    assert signal.set_wakeup_fd(-1) == -1  # the wakeup descriptor was given back too
