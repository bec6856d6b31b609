"""Reaching a Ray cluster within a stated time (``--ray-timeout``): a TCP connection to the
address first (an address that refuses fails at once), then ``ray.init`` given at most that long
(one that accepts and never answers as Ray does would take Ray minutes of retries), with the main
thread free to take SIGINT and SIGTERM meanwhile."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

LOCAL = "local"  # --ray alone: a Ray started on this machine for the batch (ray.init's own word)
POLL_SECONDS = 0.25


def reach(address: str, timeout: float) -> None:
    """A TCP connection to ``address``'s host and port within ``timeout`` seconds, or
    ConnectionError with why (refused, unreachable, no answer); 'auto' and a local Ray: nothing."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if address in (LOCAL, "auto") or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except TimeoutError:
        raise ConnectionError(f"no answer within {timeout:g} s (--ray-timeout)") from None
    except OSError as exc:
        raise ConnectionError(exc.strerror or str(exc)) from None


def init_within(timeout: float, **options: Any) -> None:
    """``ray.init(**options)`` given at most ``timeout`` seconds: Ray's own attempts at an address
    that accepts connections but does not answer as Ray does take minutes. It runs in a thread, so
    this (main) thread still takes SIGINT and SIGTERM at once; given up on, it is left to finish or
    fail on its own (a daemon thread), and TimeoutError says so."""
    import ray

    done: list[BaseException | None] = []

    def connect() -> None:
        try:
            ray.init(**options)
            done.append(None)
        except BaseException as exc:  # noqa: BLE001  (handed to the main thread)
            done.append(exc)

    thread = threading.Thread(target=connect, name="doodle4d-ray-init", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while thread.is_alive() and time.monotonic() < deadline:
        thread.join(timeout=POLL_SECONDS)
    if not done:
        raise TimeoutError(f"no answer as a Ray cluster within {timeout:g} s (--ray-timeout)")
    if done[0] is not None:
        raise done[0]
