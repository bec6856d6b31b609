"""Device and precision settings."""

import pytest
import torch

from doodle4d.core.errors import Doodle4DError
from doodle4d.core.models.devices import (
    available_devices,
    cpu_has_native_bf16,
    default_dtype,
    resolve_device,
    resolve_dtype,
)

NO_ACCELERATOR = not torch.cuda.is_available() and not torch.backends.mps.is_available()


def test_auto_picks_the_best_available_device():
    assert resolve_device("auto") == torch.device(available_devices()[0])
    assert available_devices()[-1] == "cpu"


@pytest.mark.skipif(not NO_ACCELERATOR, reason="this machine has a GPU")
def test_auto_is_cpu_without_an_accelerator():
    assert resolve_device() == torch.device("cpu")


def test_explicit_cpu_and_case_and_spaces():
    assert resolve_device(" CPU ") == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_unavailable_cuda_says_what_is_available():
    with pytest.raises(Doodle4DError, match="not available.*cpu"):
        resolve_device("cuda")


def test_missing_gpu_index_and_unknown_names_are_user_errors():
    with pytest.raises(Doodle4DError, match="not available"):
        resolve_device("cuda:99")
    with pytest.raises(Doodle4DError, match="Unknown device"):
        resolve_device("banana")


def test_dtypes():
    assert default_dtype(torch.device("cuda", 0)) == torch.float16
    cpu = torch.bfloat16 if cpu_has_native_bf16() else torch.float32
    assert default_dtype(torch.device("cpu")) == cpu
    assert resolve_dtype("auto", torch.device("cpu")) == cpu
    assert default_dtype(torch.device("mps")) == torch.float32
    assert resolve_dtype("bf16", torch.device("cuda", 0)) == torch.bfloat16
    assert resolve_dtype("FP16", torch.device("cpu")) == torch.float16
    with pytest.raises(Doodle4DError, match="Unknown precision"):
        resolve_dtype("fp8", torch.device("cpu"))


def test_native_bf16_is_read_from_the_cpu_flags(tmp_path):
    def cpu(flags: str) -> str:
        path = tmp_path / f"cpuinfo{len(flags)}"
        path.write_text(f"processor\t: 0\nflags\t\t: {flags}\nbugs\t\t: avx512_bf16\n")
        return str(path)

    assert cpu_has_native_bf16(cpu("fpu sse2 avx2 avx512f avx512_bf16 avx512_fp16"))
    assert cpu_has_native_bf16(cpu("fpu sse2 avx2 amx_tile amx_bf16"))
    assert not cpu_has_native_bf16(cpu("fpu sse2 avx2 avx512f avx512bw"))  # AVX512 alone emulates bf16
    assert not cpu_has_native_bf16(str(tmp_path / "absent"))  # not Linux
