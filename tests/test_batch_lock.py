"""The batch's hold on its output folder and its fingerprint of a result, as units: one holder at a
time, named to whoever comes second; a holder that is gone (killed) leaves the folder free; waiting
takes the folder once it is released. A fingerprint changes with an input file's content, a
setting or a model folder's files, and says which."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import pytest
from doodle4d.batch.fingerprint import changes, fingerprint
from doodle4d.batch.lock import LOCK_NAME, FolderBusy, FolderLock

HOLD = """
import sys, time
from pathlib import Path
from doodle4d.batch.lock import FolderLock
with FolderLock(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(60)
"""


def holder(out) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_holder_is_refused_with_the_first_ones_name(tmp_path):
    process = holder(tmp_path)
    try:
        busy = rf"^{tmp_path} is in use by another batch \(pid {process.pid} on "
        with pytest.raises(FolderBusy, match=busy):
            FolderLock(tmp_path).acquire()
    finally:
        process.kill()
        process.wait()


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_a_holder_that_is_gone_leaves_the_folder_free(tmp_path, how):
    process = holder(tmp_path)
    os.kill(process.pid, how)
    process.wait()
    with FolderLock(tmp_path):  # taken over: the system released the dead process's lock
        assert f'"pid": {os.getpid()}' in (tmp_path / LOCK_NAME).read_text()
    assert not (tmp_path / LOCK_NAME).exists()  # no holder named once free


def test_waiting_takes_the_folder_once_it_is_released(tmp_path):
    first, released = FolderLock(tmp_path), threading.Event()
    first.acquire()

    def release() -> None:
        released.set()
        first.release()

    threading.Timer(0.5, release).start()
    with FolderLock(tmp_path, wait=30):
        assert released.is_set()  # taken only after the first holder let go


def request(**changes) -> dict:
    generate = {"prompt": "a cat", "seed": 1, "stage1": {"iterations": 3}, "image": {"model": "owner/sd"}}
    generate.update(changes)
    return {"generate": generate}


def test_a_fingerprint_names_what_changed(tmp_path):
    sketch, model = tmp_path / "init.json", tmp_path / "model"
    sketch.write_text("[1]")
    model.mkdir()
    (model / "unet.safetensors").write_bytes(b"1234")
    base = fingerprint(request(image={"model": str(model)}), {"init": sketch, "mesh": None})
    assert changes(base, fingerprint(request(image={"model": str(model)}), {"init": sketch})) == []
    sketch.write_text("[2]")  # edited in place: the same path, another content
    assert changes(base, fingerprint(request(image={"model": str(model)}), {"init": sketch})) == [
        "the --init file's content"
    ]
    sketch.write_text("[1]")
    again = fingerprint(request(image={"model": str(model)}, stage1={"iterations": 4}), {"init": sketch})
    assert changes(base, again) == ["the settings (generate.stage1.iterations 3 → 4)"]
    (model / "unet.safetensors").write_bytes(b"12345")  # a weight replaced in place
    assert changes(base, fingerprint(request(image={"model": str(model)}), {"init": sketch})) == [
        "the model image.model"
    ]
    assert changes(None, base) == ["it records no fingerprint (an older batch made it)"]
