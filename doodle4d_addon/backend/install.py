"""Installing the backend: a virtual environment with torch and the core's packages, made step by
step with pip, each step a subprocess whose output goes to ``install.log`` in the environment.

Stdlib only (no bpy): the preferences' *Install Backend* advances a :class:`BackendInstall` from a
timer, so Blender stays responsive for the minutes pip takes, or runs it to the end when Blender
has no UI (``bpy.app.background``). :func:`torch_pip_args` is the one place that picks the torch
build for a platform.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .requirements import (  # noqa: F401  (the torch build and packages, named here too)
    BACKEND_REQUIREMENTS,
    FLAVOURS,
    TORCH_INDEX,
    torch_label,
    torch_pip_args,
    venv_python,
)

LOG_NAME = "install.log"
NO_BUILD = "No matching distribution found"  # pip's words for a package without a wheel here


@dataclass(frozen=True)
class InstallStep:
    """One subprocess of the install: ``what`` it does, in words, and its ``command``."""

    what: str
    command: list[str]


def install_steps(
    base_python: str,
    target: Path,
    platform: str,
    flavour: str,
    packages: Sequence[str] = (),
) -> list[InstallStep]:
    """The steps that make the backend in ``target``: a virtual environment of ``base_python``, a
    current pip, then ``packages`` (requirement specifiers) or, when there are none, torch for
    ``platform`` and ``flavour`` and :data:`BACKEND_REQUIREMENTS`."""
    python = str(venv_python(target, platform))
    pip = [python, "-m", "pip", "install", "--no-input"]
    steps = [
        InstallStep("creating the environment", [base_python, "-m", "venv", str(target)]),
        InstallStep("updating pip", [*pip, "--upgrade", "pip"]),
    ]
    if packages:
        return [*steps, InstallStep(f"installing {' '.join(packages)}", [*pip, *packages])]
    return [
        *steps,
        InstallStep(
            f"installing {torch_label(platform, flavour)}", [*pip, *torch_pip_args(platform, flavour)]
        ),
        InstallStep(
            "installing diffusers, transformers and the other packages", [*pip, *BACKEND_REQUIREMENTS]
        ),
    ]


class BackendInstall:
    """Runs :func:`install_steps`' steps one after another without ever waiting on one:
    :meth:`advance` starts the next step once the current one has ended. Each step's output is
    appended to ``log``; the first failing step ends the install with :attr:`error` set."""

    def __init__(self, steps: Sequence[InstallStep], log: Path) -> None:
        self.steps = list(steps)
        self.log = log
        self.error: str | None = None
        self._current = -1  # index of the running (or last run) step
        self._process: subprocess.Popen | None = None
        self._output_from = 0  # where the current step's output starts in the log
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("", encoding="utf-8")
        # The interpreter that runs pip has its own home; Blender's must not leak into it.
        self._env = {key: value for key, value in os.environ.items() if key != "PYTHONHOME"}

    @property
    def status(self) -> str:
        """ "step k of n: what", for the step running now (the last one once the install is over)."""
        k = max(self._current, 0)
        return f"step {k + 1} of {len(self.steps)}: {self.steps[k].what}"

    @property
    def finished(self) -> bool:
        return self.error is not None or (self._current == len(self.steps) - 1 and self._process is None)

    def advance(self) -> bool:
        """Check the running step and start the next one when it has ended; True once every step
        has succeeded or one has failed."""
        if self._process is not None:
            code = self._process.poll()
            if code is None:
                return False
            self._process = None
            if code != 0:
                self.error = self._failure(self._reason(code))
                return True
        if self._current == len(self.steps) - 1 or self.error is not None:
            return True
        self._current += 1
        self._start(self.steps[self._current])
        return self.finished

    def run(self, poll_s: float = 0.2) -> None:
        """Every step to the end, blocking (Blender without a UI)."""
        while not self.advance():
            time.sleep(poll_s)

    def stop(self) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.kill()

    def _start(self, step: InstallStep) -> None:
        with open(self.log, "a", encoding="utf-8") as log:  # a file, so a chatty pip never blocks
            log.write(f"=== {self.status}\n$ {subprocess.list2cmdline(step.command)}\n")
            log.flush()
            self._output_from = log.tell()
            try:
                self._process = subprocess.Popen(
                    step.command,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=self._env,
                    creationflags=getattr(subprocess, "CREATE_NO_WINDOW", 0),  # no console on Windows
                )
            except OSError as exc:
                self.error = self._failure(f"{step.command[0]} cannot be started ({exc.strerror})")

    def _reason(self, code: int) -> str:
        """pip's own last error line of the failed step, else its last line, else the exit code."""
        with open(self.log, encoding="utf-8", errors="replace") as log:
            log.seek(self._output_from)
            lines = [line.strip() for line in log.read().splitlines() if line.strip()]
        errors = [line.removeprefix("ERROR:").strip() for line in lines if line.startswith("ERROR:")]
        reason = (errors or lines or [f"it exited with code {code}"])[-1]
        return reason.rstrip(".")

    def _failure(self, reason: str) -> str:
        failed = f"Installing the backend failed at {self.status} ({reason}){_remedy(reason)}"
        return f"{failed}; the full output is in {self.log}."


def _remedy(reason: str) -> str:
    """What to do about a package with no wheel for this Python (Blender's Python moves: 3.11 in
    4.2-5.0, 3.13 in 5.1), which made the environment: Install Backend runs Blender's own."""
    if NO_BUILD not in reason:
        return ""
    python = f"Python {sys.version_info.major}.{sys.version_info.minor}"
    return (
        f": the package index has no build of it for {python} on this system, so set Backend Python to "
        "a Python that has torch and diffusers"
    )
