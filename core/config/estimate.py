"""How long a run will take and how much memory it needs, known before any weights load.

The numbers come from a table the benchmarks write (``core/config/estimate_table.json``, made by
``bench/estimate_table.py`` from the lines ``bench/stage_speed.py`` leaves in ``bench/results/``):
one row per measured combination of stage, device, precision, encoder and memory knobs, each with
its seconds per iteration, the process's peak memory (CPU: the resident set; CUDA: the allocator's
peak) and the memory of the models alone. :func:`estimate` finds the row of a request's
combination and scales it to the request's work, W = views × frames × pixels the model sees:

    within the measured range of W (two rows of the same combination):  linear between the two
    outside it (or one row):  seconds ∝ W,   peak = models + (row peak − models) · W / W_row

then multiplies by the iterations. When no row has the request's combination, the nearest one
stands in (the same stage and device) and the source says what differs: for the time, precision
and encoder weigh most; for the memory, the encoder and the memory knobs (checkpointing, slicing,
one view at a time), and a row of another precision is scaled by the element size (fp32 holds
twice the bytes of fp16/bf16). Seconds hold for the hardware measured (``hardware`` and
``threads`` in the row; a row of the same hardware is preferred) on an otherwise quiet machine;
another CPU or GPU can differ several times over.

:func:`time_left` and :class:`RateTracker` give the time left of a running stage from its measured
iteration rate, for the batch's progress line and the panel.

Standard library only, and neither torch nor bpy: Blender's own Python calls it for the panel.
"""

from __future__ import annotations

import functools
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import Doodle4DError
from ..files import parse_json
from .requests import AnimateRequest, GenerateRequest, VideoSDSettings, stage1_settings
from .stages import Stage

TABLE_PATH = Path(__file__).with_name("estimate_table.json")
MOTION_VIEW_COUNT = 2  # Stage II renders the front and the side video
# The knobs a row is measured with (bench/stage_speed.py's "options"), and how much a difference
# in each weighs when no row has the request's own: precision changes the time several times over,
# the encoder, other hardware (a row's "hardware": the CPU model or the GPU) and channels-last
# about twice, the rest less.
OPTION_WEIGHTS = {
    "dtype": 100,
    "encoder": 60,
    "hardware": 40,
    "channels_last": 10,
    "vae_checkpointing": 10,
    "vae_slicing": 3,
    "sequential_views": 3,
    "sdpa": 3,
    "compile": 1,
}
# The same for the peak memory: what it depends on is the encoder and the memory knobs; another
# precision is converted by its element size (ITEMSIZE).
MEMORY_WEIGHTS = {
    "encoder": 100,
    "vae_checkpointing": 50,
    "vae_slicing": 20,
    "sequential_views": 20,
    "dtype": 5,
    "channels_last": 2,
    "sdpa": 2,
    "compile": 1,
}
ITEMSIZE = {"fp32": 4, "fp16": 2, "bf16": 2}
GIB = 2**30


@dataclass(frozen=True)
class Estimate:
    """What one stage of a run is expected to take: ``seconds_per_iteration`` × ``iterations`` =
    ``total_seconds``, and ``peak_bytes`` of memory at its peak (the models included). ``source``
    says which measurements it comes from and how they were scaled; ``row`` and ``memory_row`` are
    the table rows of the time and of the peak (None when there is none, and then the numbers are
    None too). ``warning`` is one sentence when ``device_memory`` (bytes free on the device, if
    known) is less than the peak."""

    stage: int
    device: str
    dtype: str
    iterations: int
    seconds_per_iteration: float | None
    total_seconds: float | None
    peak_bytes: int | None
    source: str
    row: Mapping[str, Any] | None = None
    memory_row: Mapping[str, Any] | None = None
    device_memory: int | None = None
    warning: str | None = None

    def summary(self) -> str:
        """One line, e.g. "Stage I: about 1 d 14 h (4000 iterations × 34.8 s), peak memory about
        5.0 GiB (cpu, bf16)"; "rough" when the nearest measurement has other options."""
        stage = Stage.numbered(self.stage).label
        if self.total_seconds is None or self.peak_bytes is None:
            return f"{stage}: no estimate for {self.device} {self.dtype} ({self.source})"
        rough = ", rough: measured with other options" if "measured with" in self.source else ""
        return (
            f"{stage}: about {format_duration(self.total_seconds)} ({self.iterations} iterations × "
            f"{self.seconds_per_iteration:.3g} s), peak memory about {format_bytes(self.peak_bytes)} "
            f"({self.device}, {self.dtype}{rough})"
        )


@dataclass(frozen=True)
class Table:
    """The measured rows (``bench/estimate_table.py`` writes them; see its docstring for a row)."""

    rows: tuple[Mapping[str, Any], ...]
    path: str = ""
    about: str = ""


@functools.cache
def load_table(path: str | os.PathLike[str] = TABLE_PATH) -> Table:
    """The estimate table at ``path`` (the one shipped in ``core/`` by default), read once."""
    try:
        data = parse_json(Path(path).read_bytes(), f"The estimate table {Path(path).name}")
    except OSError as exc:
        raise Doodle4DError(
            f"The estimate table {path} cannot be read ({exc.strerror or exc}): rebuild it with "
            "`python -m bench.estimate_table`."
        ) from exc
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise Doodle4DError(
            f"The estimate table {path} holds no rows: rebuild it with `python -m bench.estimate_table`."
        )
    return Table(tuple(data["rows"]), str(path), str(data.get("about", "")))


# ------------------------------------------------------------------------------------ estimate


def estimate(
    request: GenerateRequest | AnimateRequest,
    *,
    device: str | None = None,
    device_memory: int | None = None,
    table: Table | None = None,
    cpuinfo: str = "/proc/cpuinfo",
) -> Estimate | None:
    """The time and peak memory of the stage ``request`` runs (Stage I for a
    :class:`GenerateRequest`, Stage II for an :class:`AnimateRequest`), or None when it loads no
    model (a mesh alone). ``device``: where it runs ("cpu", "cuda:0"; default the request's own,
    "auto" resolved by :func:`device_name`); ``device_memory``: bytes free there (e.g.
    :func:`available_memory`), for the warning; ``table``: the shipped one by default. The toy
    priors (:mod:`core.config.toy_settings`) get None too: the table is made for the real models' sizes,
    and a toy run takes seconds to a few minutes (docs/models.md)."""
    from .toy_settings import is_toy

    if is_toy((request.image if isinstance(request, GenerateRequest) else request.video).model):
        return None
    if isinstance(request, GenerateRequest):
        if not request.prompt.strip():
            return None
        stage, settings = 1, request.image
        stage1 = stage1_settings(request)
        iterations = stage1.iterations
        pixels = settings.resolution**2
        views = len(stage1.views)
        # The time follows the expected views per iteration, the peak the iterations with the top view.
        work = (views + stage1.top_view_probability) * pixels
        peak_work = (views + (1 if stage1.top_view_probability > 0 else 0)) * pixels
    elif isinstance(request, AnimateRequest):
        stage = 2
        stage2 = request.stage2
        iterations = stage2.iterations
        size = request.video.resolution
        pixels = size**2 if size else stage2.camera.width * stage2.camera.height
        work = peak_work = MOTION_VIEW_COUNT * stage2.num_frames * pixels
    else:
        raise TypeError(
            f"estimate takes a GenerateRequest or an AnimateRequest, not {type(request).__name__}"
        )
    device = device_name(device or request.device)
    kind = device.split(":")[0]
    options = {**request_options(request, kind, cpuinfo), "hardware": hardware(device, cpuinfo)}
    try:
        table = table or load_table()
    except Doodle4DError as exc:
        return Estimate(stage, kind, options["dtype"], iterations, None, None, None, str(exc).rstrip("."))
    group, differs = _nearest_group(table.rows, stage, kind, options, OPTION_WEIGHTS)
    memory_group, memory_differs = _nearest_group(table.rows, stage, kind, options, MEMORY_WEIGHTS)
    if not group:
        source = "not measured yet: run bench/stage_speed.py there, then bench/estimate_table.py"
        return Estimate(stage, kind, options["dtype"], iterations, None, None, None, source)
    seconds, row, how = _scaled(group, work, "seconds_per_iteration")
    peak, memory_row, memory_how = _scaled(memory_group, peak_work, "peak_bytes")
    measured_dtype = memory_row["options"].get("dtype")
    if measured_dtype != options["dtype"] and {measured_dtype, options["dtype"]} <= set(ITEMSIZE):
        factor = ITEMSIZE[options["dtype"]] / ITEMSIZE[measured_dtype]
        peak *= factor
        memory_how += f", ×{factor:g} for {options['dtype']}"
    time_source = _source(row, how, differs)
    memory_source = _source(memory_row, memory_how, [k for k in memory_differs if k != "dtype"])
    source = time_source if memory_source == time_source else f"time {time_source}; memory {memory_source}"
    total = seconds * iterations
    warning = None
    if device_memory is not None and peak > device_memory:
        warning = memory_warning(stage, kind, int(peak), device_memory)
    return Estimate(
        stage, kind, options["dtype"], iterations, round(seconds, 3), round(total, 1), int(peak),
        source, row, memory_row, device_memory, warning,
    )  # fmt: skip


def _source(row: Mapping[str, Any], how: str, differs: Sequence[str]) -> str:
    """Where a number comes from: the row's file:line, how it was scaled, what the row differs in."""
    text = f"{row.get('source', 'measured')}{how}"
    if differs:
        measured = {**row["options"], "hardware": row.get("hardware") or "other hardware"}
        text += " (measured with " + ", ".join(f"{k}={measured.get(k)}" for k in differs) + ")"
    return text


def memory_warning(stage: int, device: str, peak: int, free: int) -> str:
    """The one sentence shown when the device has less memory than the estimate."""
    lever = (
        "use fewer frames, Low Memory or the tiny encoder"
        if stage == 2
        else "use Low Memory, a lower model resolution or the tiny encoder"
    )
    where = "this computer" if device == "cpu" else f"the {device.upper()} device"
    return (
        f"{Stage.numbered(stage).label} needs about {format_bytes(peak)} at its peak but {where} has "
        f"{format_bytes(free)} free: {lever}, or expect it to fail or swap."
    )


def request_options(
    request: GenerateRequest | AnimateRequest, device: str, cpuinfo: str = "/proc/cpuinfo"
) -> dict:
    """The knobs ``request`` runs with on ``device`` ("cpu", "cuda", "mps"), as
    ``bench/stage_speed.py`` names them: what ``core.guidance.registry.prior_knobs`` and
    ``core.models.devices.auto_on_cpu`` make of the request (None is on for the CPU; Low Memory forces
    slicing and checkpointing on, and Stage II's views one at a time). The product runs SDPA
    attention and no ``torch.compile``."""
    settings = request.image if isinstance(request, GenerateRequest) else request.video
    on_cpu = device == "cpu"

    def auto(value: bool | None) -> bool:
        return on_cpu if value is None else bool(value)

    return {
        "dtype": precision(request.precision, device, cpuinfo),
        "sdpa": True,
        "channels_last": auto(settings.channels_last),
        "compile": False,
        "sequential_views": isinstance(settings, VideoSDSettings)
        and (request.low_memory or not settings.batch_views),
        "vae_slicing": request.low_memory or auto(settings.enable_vae_slicing),
        "vae_checkpointing": request.low_memory or auto(settings.gradient_checkpointing),
        "encoder": settings.encoder,
    }


def _nearest_group(
    rows: Sequence[Mapping[str, Any]],
    stage: int,
    device: str,
    options: Mapping[str, Any],
    weights: Mapping[str, int],
) -> tuple[list[Mapping[str, Any]], list[str]]:
    """The rows of ``stage`` on ``device`` measured with the options nearest ``options`` (each
    difference costs its ``weights``; all rows of one combination), and the option names in which
    they differ."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for row in rows:
        if row.get("stage") == stage and str(row.get("device", "")).split(":")[0] == device:
            measured = {**row["options"], "hardware": row.get("hardware")}
            key = tuple(sorted((k, measured.get(k)) for k in OPTION_WEIGHTS))
            groups.setdefault(key, []).append(row)
    if not groups:
        return [], []

    def distance(key: tuple) -> tuple[int, int]:
        measured = dict(key)
        cost = sum(w for k, w in weights.items() if measured.get(k) != options.get(k))
        # Of equals, the same hardware's (a memory estimate does not weigh it, but it is nearer).
        return cost, sum(1 for k in OPTION_WEIGHTS if measured.get(k) != options.get(k))

    key = min(groups, key=distance)
    measured = dict(key)
    return groups[key], [k for k in weights if measured.get(k) != options.get(k)]


def _scaled(group: Sequence[Mapping[str, Any]], work: float, what: str) -> tuple[float, Mapping, str]:
    """``what`` (seconds or peak bytes) at ``work``, from the rows of one combination: linear
    between the two rows around it, else scaled from the nearest (seconds ∝ W; the peak's part
    above the models ∝ W). Returns the value, the nearest row, and how it was scaled."""
    rows = sorted(group, key=lambda r: r["work"])
    nearest = min(rows, key=lambda r: abs(math.log(r["work"] / work)))
    below = [r for r in rows if r["work"] <= work]
    above = [r for r in rows if r["work"] >= work]
    if below and above and below[-1]["work"] != above[0]["work"]:
        lo, hi = below[-1], above[0]
        u = (work - lo["work"]) / (hi["work"] - lo["work"])
        return lo[what] + u * (hi[what] - lo[what]), nearest, f", between {_shape(lo)} and {_shape(hi)}"
    ratio = work / nearest["work"]
    if what == "peak_bytes":
        value = nearest["model_bytes"] + (nearest["peak_bytes"] - nearest["model_bytes"]) * ratio
    else:
        value = nearest[what] * ratio
    how = "" if abs(ratio - 1) < 1e-9 else f", scaled ×{ratio:.3g} from {_shape(nearest)}"
    return value, nearest, how


def _shape(row: Mapping[str, Any]) -> str:
    size = row.get("size")
    if row.get("stage") == 2:
        return f"{row.get('frames')} frames at {size}²"
    return f"{row.get('views')} views at {size}²"


# ------------------------------------------------------------------------- device and precision


def device_name(setting: str) -> str:
    """The device a setting names, as core.models.devices.resolve_device would choose it, without torch:
    ``auto`` is CUDA when ``nvidia-smi`` lists a GPU, then Apple's MPS on an arm64 Mac, then the
    CPU; ``cuda`` is ``cuda:0``."""
    name = (setting or "auto").strip().lower()
    if name == "auto":
        return _auto_device()
    return "cuda:0" if name == "cuda" else name


@functools.cache  # the panel asks as it draws: nvidia-smi runs once
def _auto_device() -> str:
    if _nvidia_smi(["-L"]):
        return "cuda:0"
    return "mps" if sys.platform == "darwin" and platform.machine() == "arm64" else "cpu"


def available_memory(device: str) -> int | None:
    """Bytes free on ``device`` now, or None when that cannot be told without torch: the CPU's
    ``MemAvailable`` (Linux), a CUDA GPU's free memory from ``nvidia-smi``."""
    kind, _, index = device.partition(":")
    if kind == "cpu":
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
        try:
            return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    if kind == "cuda":
        out = _nvidia_smi(["--query-gpu=memory.free", "--format=csv,noheader,nounits", "-i", index or "0"])
        try:
            return int(out.split()[0]) * 2**20 if out else None
        except ValueError:
            return None
    return None


def _nvidia_smi(args: list[str]) -> str:
    """``nvidia-smi``'s output, or "" when there is none (no NVIDIA driver, or it fails)."""
    tool = shutil.which("nvidia-smi")
    if tool is None:
        return ""
    try:
        done = subprocess.run([tool, *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def precision(setting: str, device: str, cpuinfo: str = "/proc/cpuinfo") -> str:
    """The dtype a precision setting becomes on ``device`` ("cpu", "cuda", "mps"):
    ``core.models.devices.default_dtype`` for ``auto`` (fp16 on CUDA, bf16 on a CPU with bf16 in
    hardware, otherwise fp32), the setting itself otherwise."""
    name = (setting or "auto").strip().lower()
    if name != "auto":
        return name
    if device == "cuda":
        return "fp16"
    if device == "cpu" and cpu_has_native_bf16(cpuinfo):
        return "bf16"
    return "fp32"


@functools.cache
def hardware(device: str, cpuinfo: str = "/proc/cpuinfo") -> str | None:
    """What ``device`` is, as bench/stage_speed.py records it with its rows: the CPU's model name
    ("AMD EPYC") from /proc/cpuinfo, a CUDA GPU's name from ``nvidia-smi``; None when unknown."""
    kind, _, index = device.partition(":")
    if kind == "cuda":
        return _nvidia_smi(["--query-gpu=name", "--format=csv,noheader", "-i", index or "0"]) or None
    if kind != "cpu":
        return None
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() or None
    except OSError:
        pass
    return None


# Here, not in core.models.devices (which imports torch): Blender's Python calls the estimate, and
# core.models.devices' precision choice imports this one.
@functools.cache
def cpu_has_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU multiplies bf16 in hardware: x86 AVX512-BF16 or AMX-BF16 in /proc/cpuinfo.

    Elsewhere (macOS, Windows, ARM) it answers False, so ``auto`` stays fp32 there: bf16 without
    hardware support is emulated and can be slower than fp32.
    """
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return False
    lines = [line for line in text.splitlines() if line.startswith("flags")]
    flags = set(lines[0].split(":", 1)[1].split()) if lines else set()
    return bool({"avx512_bf16", "amx_bf16"} & flags)


# ------------------------------------------------------------------------------------ time left


def time_left(iteration: int, total: int, elapsed_s: float, start_iteration: int = 0) -> float | None:
    """Seconds left at the measured rate: (total − iteration) · elapsed / (iteration − start),
    ``elapsed_s`` being the time since ``start_iteration`` was done; None before any iteration has
    been timed."""
    done = iteration - start_iteration
    if done <= 0 or elapsed_s < 0:
        return None
    return max(total - iteration, 0) * elapsed_s / done


@dataclass
class RateTracker:
    """The time left of a running stage, from progress events (iteration i of ``total``).

    The clock starts at the first event seen (loading the models and the first iteration are not
    timed, and a resumed run starts where it resumed); from the second event on the time left is
    :func:`time_left` of the measured rate, before that ``seconds_per_iteration`` (an
    :class:`Estimate`'s, if given) times the iterations left."""

    total: int
    seconds_per_iteration: float | None = None
    clock: Callable[[], float] = field(default=time.monotonic, repr=False)
    _first: tuple[int, float] | None = field(default=None, init=False, repr=False)

    def update(self, iteration: int, now: float | None = None) -> float | None:
        """Seconds left after ``iteration`` is done (None while nothing tells)."""
        now = self.clock() if now is None else now
        if self._first is None or iteration < self._first[0]:  # the first event, or a restart
            self._first = (iteration, now)
        start, started = self._first
        measured = time_left(iteration, self.total, now - started, start)
        if measured is not None:
            return measured
        if self.seconds_per_iteration is None:
            return None
        return max(self.total - iteration, 0) * self.seconds_per_iteration


# ------------------------------------------------------------------------------------- wording


def format_duration(seconds: float) -> str:
    """ "45 s", "12 min", "3 h 20 min", "1 d 14 h": two units at most."""
    seconds = max(0.0, float(seconds))
    if seconds < 90:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    if minutes < 60:
        return f"{minutes} min"
    if minutes < 24 * 60:
        hours, minutes = divmod(minutes, 60)
        return f"{hours} h" + (f" {minutes} min" if minutes else "")
    days, hours = divmod(round(seconds / 3600), 24)
    return f"{days} d" + (f" {hours} h" if hours else "")


def format_bytes(count: float) -> str:
    """ "4.5 GiB", "820 MiB"."""
    if count >= GIB:
        return f"{count / GIB:.1f} GiB"
    return f"{count / 2**20:.0f} MiB"
