"""Install Backend and the preferences' model download.

Fast: the torch build each platform gets, the steps an install runs, and what the worker's
environment gains from the preferences. In Blender 5.0 and 4.5 (tests/blender_scripts/
backend_install.py, the installed extension): Install Backend's real steps against the package
index this machine reaches, with ``six`` in place of torch, the failure of a package that does not
exist, the refusals while online access is off, and Download Models with local and uncached
references (the hub itself is not reachable here).
"""

from __future__ import annotations

import os
import sys

import pytest

from doodle4d.backend.install import (
    BACKEND_REQUIREMENTS,
    TORCH_INDEX,
    BackendInstall,
    InstallStep,
    install_steps,
    torch_pip_args,
    venv_python,
)
from doodle4d.backend.worker_client import worker_environment
from tests.helpers import ROOT, run_blender_script

CU128 = "https://download.pytorch.org/whl/cu128"
CPU = "https://download.pytorch.org/whl/cpu"


@pytest.mark.parametrize(
    ("platform", "flavour", "expected"),
    [
        ("linux", "GPU", ["torch", "--index-url", CU128]),
        ("linux", "CPU", ["torch", "--index-url", CPU]),
        ("win32", "GPU", ["torch", "--index-url", CU128]),
        ("win32", "CPU", ["torch", "--index-url", CPU]),
        ("darwin", "GPU", ["torch"]),  # PyPI's macOS wheel has Metal (MPS); there is no CUDA build
        ("darwin", "CPU", ["torch"]),
    ],
)
def test_torch_build_is_cuda_on_linux_and_windows_and_the_default_wheel_on_macos(platform, flavour, expected):
    assert torch_pip_args(platform, flavour) == expected
    assert set(TORCH_INDEX) == {"GPU", "CPU"}


def test_an_unknown_flavour_is_refused():
    with pytest.raises(ValueError, match="unknown torch flavour 'ROCM'"):
        torch_pip_args("linux", "ROCM")


def test_default_install_is_venv_pip_torch_then_the_core_packages(tmp_path):
    steps = install_steps("/blender/python", tmp_path, "win32", "GPU")
    python = str(tmp_path / "Scripts" / "python.exe")
    assert [s.what for s in steps] == [
        "creating the environment",
        "updating pip",
        "installing torch (CUDA 12.8)",
        "installing diffusers, transformers and the other packages",
    ]
    assert steps[0].command == ["/blender/python", "-m", "venv", str(tmp_path)]
    assert all(s.command[:4] == [python, "-m", "pip", "install"] for s in steps[1:])
    assert steps[2].command[-3:] == ["torch", "--index-url", CU128]
    assert steps[3].command[-len(BACKEND_REQUIREMENTS) :] == BACKEND_REQUIREMENTS
    mac = install_steps("/usr/bin/python3", tmp_path, "darwin", "GPU")
    assert mac[2].what == "installing torch (Metal)" and mac[2].command[-1] == "torch"
    assert mac[2].command[0] == str(tmp_path / "bin" / "python") == str(venv_python(tmp_path, "darwin"))


def test_given_packages_replace_torch_and_the_core_packages(tmp_path):
    steps = install_steps(sys.executable, tmp_path, "linux", "CPU", ["six", "idna==3.7"])
    assert [s.what for s in steps][2:] == ["installing six idna==3.7"]
    assert steps[2].command[-2:] == ["six", "idna==3.7"]


def test_a_step_that_cannot_start_fails_in_one_sentence_naming_it(tmp_path):
    log = tmp_path / "install.log"
    install = BackendInstall([InstallStep("creating the environment", [str(tmp_path / "no-python")])], log)
    assert install.advance() is True
    assert install.error.startswith(
        f"Installing the backend failed at step 1 of 1: creating the environment ({tmp_path / 'no-python'} "
        "cannot be started ("
    )
    assert install.error.endswith(f"; the full output is in {log}.") and "\n" not in install.error


def test_steps_advance_one_at_a_time_and_stop_at_the_first_failure(tmp_path):
    ok = [sys.executable, "-c", "print('fine')"]
    bad = [sys.executable, "-c", "import sys; print('ERROR: it broke.'); print('[notice] x'); sys.exit(3)"]
    steps = [InstallStep("one", ok), InstallStep("two", bad), InstallStep("three", ok)]
    install = BackendInstall(steps, tmp_path / "install.log")
    seen = []
    while not install.advance():
        seen.append(install.status)
    assert seen[0] == "step 1 of 3: one" and seen[-1] == "step 2 of 3: two"
    assert "step 3 of 3: three" not in seen
    assert install.error.startswith("Installing the backend failed at step 2 of 3: two (it broke);")
    log = (tmp_path / "install.log").read_text()
    assert "=== step 1 of 3: one" in log and "fine" in log and "=== step 3" not in log


def test_the_worker_gets_the_models_folder_and_goes_offline_with_blender():
    assert worker_environment("", True) == {}
    assert worker_environment("/data/models", True) == {"HF_HUB_CACHE": "/data/models"}
    assert worker_environment("/data/models", False) == {
        "HF_HUB_CACHE": "/data/models",
        "HF_HUB_OFFLINE": "1",
    }
    assert worker_environment("", False) == {"HF_HUB_OFFLINE": "1"}


@pytest.mark.blender
@pytest.mark.network
@pytest.mark.slow
def test_install_backend_and_download_models_in_blender(tmp_path, blender_python, extension_zip):
    """Real pip against this machine's package index (a venv with six), the one-sentence failure
    of a missing package, the refusals while online access is off, and Download Models."""
    env = dict(
        os.environ,
        BLENDER_USER_RESOURCES=str(tmp_path / "user"),
        HF_HUB_OFFLINE="1",  # the hub is not reachable here: say so rather than wait on retries
        OMP_NUM_THREADS="1",
    )
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    script = ROOT / "tests" / "blender_scripts" / "backend_install.py"
    run_blender_script(blender_python, script, extension_zip, sys.executable, scratch, env=env, timeout=600)


def test_a_package_with_no_build_for_this_python_says_to_point_at_another_python(tmp_path):
    """Blender's Python moves (3.11 in 4.2-5.0, 3.13 in 5.1): a release without wheels for it is
    refused in one sentence that says what to do, not only pip's words."""
    no_wheel = "print('ERROR: No matching distribution found for torch'); raise SystemExit(1)"
    steps = [InstallStep("installing torch (CPU)", [sys.executable, "-c", no_wheel])]
    install = BackendInstall(steps, tmp_path / "install.log")
    install.run(poll_s=0.05)
    python = f"Python {sys.version_info.major}.{sys.version_info.minor}"
    assert install.error.startswith(
        "Installing the backend failed at step 1 of 1: installing torch (CPU) (No matching distribution "
        f"found for torch): the package index has no build of it for {python} on this system"
    ), install.error
    assert "set Backend Python to a Python that has torch and diffusers" in install.error
    assert install.error.count(". ") == 0 and "\n" not in install.error
