"""The batch's hold on its output folder and its fingerprint of a result, as units: one holder at a
time, named to whoever comes second; a holder that is gone (killed) leaves the folder free; waiting
takes the folder once it is released. A fingerprint changes with an input file's content, a
setting or a model folder's files, and says which."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from doodle4d.batch.fingerprint import changes, fingerprint
from doodle4d.batch.lock import LOCK_NAME, FolderBusy, FolderLock
from tests.helpers import MESH, batch_in_process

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


# ------------------------------------------------------------- what is planted at the note's name
def plant(out: Path, kind: str, elsewhere: Path) -> None:
    """Something that is not a holder's note at ``out/.doodle4d.lock``; ``elsewhere`` is a user's
    folder outside ``out`` holding ``theirs.txt`` (what a link points at)."""
    note, theirs = out / LOCK_NAME, elsewhere / "theirs.txt"
    if kind == "a link to a user's file":
        note.symlink_to(theirs)
    elif kind == "a hard link to a user's file":
        os.link(theirs, note)
    elif kind == "a dangling link":
        note.symlink_to(elsewhere / "made-by-the-batch.txt")
    elif kind == "a link to a folder":
        note.symlink_to(elsewhere, target_is_directory=True)
    elif kind == "a folder":
        note.mkdir()
        (note / "kept.txt").write_text("kept")
    elif kind == "a FIFO":
        os.mkfifo(note)
    elif kind == "a socket":
        with contextlib.chdir(out):  # a relative name: a socket's path is at most 108 bytes
            server = socket.socket(socket.AF_UNIX)
            server.bind(LOCK_NAME)
            server.close()
    elif kind == "a read-only user's file":
        note.write_text("my notes, not a lock\n")
        note.chmod(0o444)
    elif kind == "a user's file of the same name":
        note.write_text('{"mine": true}\n')


PLANTED = {
    "a link to a user's file": "a symbolic link",
    "a hard link to a user's file": "a hard link",
    "a dangling link": "a symbolic link",
    "a link to a folder": "a symbolic link",
    "a folder": "a folder",
    "a FIFO": "a named pipe",
    "a socket": "a socket",
    "a read-only user's file": "a file that is not a holder's note",
    "a user's file of the same name": "a file that is not a holder's note",
}


def state(root: Path) -> dict:
    """Every entry under ``root`` (links not followed): its kind, mode and bytes."""
    found = {}
    for path in sorted(root.rglob("*")):
        info = path.lstat()
        data = (
            path.read_bytes()
            if stat.S_ISREG(info.st_mode)
            else os.readlink(path)
            if path.is_symlink()
            else b""
        )
        found[str(path.relative_to(root))] = (stat.S_IFMT(info.st_mode), stat.S_IMODE(info.st_mode), data)
    return found


@pytest.mark.parametrize("kind", list(PLANTED))
def test_anything_but_a_note_at_the_notes_name_is_refused_and_left_as_it_is(tmp_path, cube, kind):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "theirs.txt").write_text("the user's own words\n")
    plant(out, kind, elsewhere)
    before = state(tmp_path)
    done = threading.Event()
    result = []
    runner = threading.Thread(
        target=lambda: (result.append(batch_in_process("--mesh", str(cube), "--out", str(out), *MESH,
                                                       cwd=tmp_path)), done.set()),
        daemon=True,
    )  # fmt: skip
    runner.start()
    assert done.wait(60), "the batch hangs on what is at the note's name"
    (ran,) = result
    assert ran.returncode == 2, ran.stderr[-2000:]
    (line,) = ran.stderr.splitlines()  # one line, before anything ran
    assert line.startswith(f"doodle4d.batch: error: {out / LOCK_NAME} is {PLANTED[kind]}"), line
    assert line.endswith(f", where a batch names its holder: move it out of {out}, or choose another --out.")
    assert state(tmp_path) == before  # nothing written through it, nothing removed, nothing made


@pytest.mark.parametrize("note", ["", '{"pid": 1, "host": "gone", "since": "2026-01-01 00:00:00"}'])
@pytest.mark.parametrize("mode", [0o644, 0o444])
def test_a_stale_note_of_a_killed_batch_is_replaced_not_written_through(tmp_path, note, mode):
    path = tmp_path / LOCK_NAME
    path.write_text(note)
    path.chmod(mode)
    with FolderLock(tmp_path):
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not os.path.lexists(path)


def test_the_holder_removes_only_the_note_it_wrote(tmp_path):
    (tmp_path / "theirs.txt").write_text("the user's own words\n")
    lock = FolderLock(tmp_path)
    lock.acquire()
    (tmp_path / LOCK_NAME).unlink()
    (tmp_path / LOCK_NAME).symlink_to(tmp_path / "theirs.txt")  # put there while the batch ran
    lock.release()
    assert (tmp_path / LOCK_NAME).is_symlink()
    assert (tmp_path / "theirs.txt").read_text() == "the user's own words\n"


@pytest.mark.parametrize("kind", ["a FIFO", "a link to a user's file"])
def test_a_second_batch_reads_the_holders_name_without_following_or_hanging(tmp_path, kind):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "theirs.txt").write_text('{"pid": 99, "host": "theirs", "since": "then"}')
    first = FolderLock(out)
    first.acquire()
    try:
        (out / LOCK_NAME).unlink()
        plant(out, kind, elsewhere)
        raised = []
        second = threading.Thread(target=lambda: raised.append(catch(FolderLock(out).acquire)), daemon=True)
        second.start()
        second.join(10)
        assert raised, "the second batch hangs reading the holder's note"
        assert isinstance(raised[0], FolderBusy) and "its holder has not written its name yet" in str(
            raised[0]
        )
    finally:
        first.release()


def catch(call) -> BaseException | None:
    try:
        call()
    except BaseException as exc:  # noqa: BLE001  (the test looks at what it was)
        return exc
    return None


# ------------------------------------------------------------------------ a signal while it waits
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_while_wait_waits_for_the_folder_is_one_line_and_its_status(tmp_path, cube, signum):
    out = tmp_path / "out"
    out.mkdir()
    holder_lock = FolderLock(out)
    holder_lock.acquire()
    note = (out / LOCK_NAME).read_bytes()
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signum))
    timer.start()
    try:
        result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, "--wait", "60", cwd=tmp_path)
    finally:
        timer.cancel()
        holder_lock.release()
    assert result.returncode == 128 + signum, result.stderr[-2000:]
    name = signal.Signals(signum).name
    assert result.stderr.splitlines() == [f"doodle4d.batch: interrupted by {name} before any prompt ran"]
    assert note  # the holder's note was there, and its holder removed it itself
    assert sorted(p.name for p in out.iterdir()) == []


# ---------------------------------------------------------------- contents, not sizes and times
def replaced_keeping_size_and_time(path: Path) -> None:
    """Another file of the same size at ``path``, with its old times (``cp -p``, ``rsync -a``)."""
    info = path.stat()
    path.write_bytes(bytes(255 - b for b in path.read_bytes()))
    os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (info.st_size, info.st_mtime_ns)


MODELS = {  # (request, key of the model, what changes) for each kind of local model
    "an image model folder": ("generate", ("image", "model"), "unet/diffusion_pytorch_model.safetensors"),
    "an image model single file": ("generate", ("image", "model"), ""),
    "a video model folder": ("animate", ("video", "model"), "unet/diffusion_pytorch_model.safetensors"),
    "a tiny encoder folder": (
        "generate",
        ("image", "tiny_encoder_model"),
        "diffusion_pytorch_model.safetensors",
    ),
    "a model folder's config": ("generate", ("image", "model"), "scheduler/scheduler_config.json"),
}


@pytest.mark.parametrize("kind", list(MODELS))
def test_a_model_file_replaced_with_its_size_and_time_kept_is_a_change(tmp_path, kind):
    name, (part, key), inside = MODELS[kind]
    model = tmp_path / ("sd.safetensors" if not inside else "model")
    weight = model / inside if inside else model
    weight.parent.mkdir(parents=True, exist_ok=True)
    weight.write_bytes(b"weights of the first model")
    requests = {name: {part: {key: str(model)}}}
    base = fingerprint(requests, {})
    replaced_keeping_size_and_time(weight)
    assert changes(base, fingerprint(requests, {})) == [f"the model {part}.{key}"]


@pytest.mark.parametrize("flag", ["init", "document", "mesh"])
def test_an_input_replaced_with_its_size_and_time_kept_is_a_change_in_the_same_process(tmp_path, flag):
    path = tmp_path / "input"
    path.write_bytes(b"the first content")
    base = fingerprint({}, {flag: path})  # hashed once, and kept for the rest of the process
    replaced_keeping_size_and_time(path)
    assert changes(base, fingerprint({}, {flag: path})) == [f"the --{flag} file's content"]


@pytest.mark.parametrize("kind", ["a link to a user's file", "a hard link to a user's file", "a FIFO"])
def test_a_traceback_is_never_appended_through_what_is_planted_at_errors_log(tmp_path, kind):
    from doodle4d.batch.outputs import failure_line
    from doodle4d.batch.plan import PromptEntry

    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (elsewhere / "theirs.txt").write_text("the user's own words\n")
    log = out / "errors.log"
    {"a link to a user's file": lambda: log.symlink_to(elsewhere / "theirs.txt"),
     "a hard link to a user's file": lambda: os.link(elsewhere / "theirs.txt", log),
     "a FIFO": lambda: os.mkfifo(log)}[kind]()  # fmt: skip
    before = state(tmp_path)
    line = failure_line("ValueError: boom", "Traceback ...", out / "cube", PromptEntry("", "", 0), log)
    assert line.startswith("ValueError: boom (its traceback could not be written to ") and "\n" not in line
    assert state(tmp_path) == before


@pytest.mark.parametrize("name", ["summary.json", "errors.log"])
def test_a_folder_where_the_batch_writes_its_summary_or_log_is_refused_before_anything_runs(
    tmp_path, cube, name
):
    out = tmp_path / "out"
    (out / name).mkdir(parents=True)
    (out / name / "kept.txt").write_text("kept")
    before = state(tmp_path)
    result = batch_in_process("--mesh", str(cube), "--out", str(out), *MESH, cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.splitlines() == [
        f"doodle4d.batch: error: {out / name} is a folder, where the batch writes its {name}: move it out of "
        f"{out}, or choose another --out"
    ]
    assert state(tmp_path) == before
