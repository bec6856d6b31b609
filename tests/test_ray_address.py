"""A Ray address that cannot be reached fails in one line with the address, within --ray-timeout:
one that refuses at once, one that accepts the connection and never answers as Ray does; a signal
while the batch waits for the cluster stops it at once (exit 130 / 143), not after Ray's retries."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from tests.helpers import ENV, MESH, said

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def silent_server() -> tuple[socket.socket, int, list]:
    """A port that accepts connections and never says a word, and the connections it accepted
    (kept open: held, never answered)."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    accepted: list = []
    threading.Thread(target=lambda: accepted.extend(server.accept() for _ in range(999)), daemon=True).start()
    return server, server.getsockname()[1], accepted


def closed_port() -> int:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there now
    return port


def batch(tmp_path, cube, address: str, *more: str) -> subprocess.Popen:
    out = str(tmp_path / "out")
    args = ["--mesh", str(cube), "--no-motion", "--out", out, *MESH, "--ray", address, *more]
    return subprocess.Popen([sys.executable, "-m", "doodle4d.batch", *args], cwd=tmp_path, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_address_that_refuses_fails_in_one_line(tmp_path, cube, scheme):
    address = f"{scheme}127.0.0.1:{closed_port()}"
    run = batch(tmp_path, cube, address, "--ray-timeout", "5")
    stdout, stderr = run.communicate(timeout=120)
    assert run.returncode == 2 and stdout == ""
    assert said(stderr)[-1].startswith(f"doodle4d.batch: error: Cannot reach the Ray cluster '{address}' (")
    assert "Traceback" not in stderr and not (tmp_path / "out" / "cube").exists()


def test_an_address_that_never_answers_gives_up_after_the_timeout(tmp_path, cube):
    server, port, _ = silent_server()
    try:
        start = time.monotonic()
        run = batch(tmp_path, cube, f"127.0.0.1:{port}", "--ray-timeout", "2")
        stdout, stderr = run.communicate(timeout=120)  # Ray's own retries: 20 s and more
        waited = time.monotonic() - start
    finally:
        server.close()
    assert run.returncode == 2, stderr[-2000:]
    assert said(stderr)[-1].startswith(
        f"doodle4d.batch: error: Cannot reach the Ray cluster '127.0.0.1:{port}' ("
    )
    assert waited < 60, f"gave up after {waited:.1f} s"  # the bound the flag sets, with Ray's import


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_while_waiting_for_the_cluster_stops_the_batch(tmp_path, cube, signum, status):
    server, port, accepted = silent_server()
    try:
        run = batch(tmp_path, cube, f"127.0.0.1:{port}", "--ray-timeout", "600")
        deadline = time.monotonic() + 120
        while not accepted and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # until Ray has connected: the batch waits inside its attempts
        assert accepted and run.poll() is None, "the batch never reached the cluster's address"
        time.sleep(0.5)
        run.send_signal(signum)
        stdout, stderr = run.communicate(timeout=30)  # Ray alone would retry for 600 s
    finally:
        server.close()
        if run.poll() is None:
            run.kill()
    assert run.returncode == status, stderr[-2000:]
    assert "Traceback" not in stderr and not list((tmp_path / "out").glob(".*.partial"))
