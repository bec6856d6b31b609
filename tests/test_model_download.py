"""Models ahead of a job: the worker's ``download`` request, and a job's "downloading" notice.

The hub is not reachable here, so what is checked is everything short of the transfer itself:
which files a download fetches (from real repos' file lists), the progress events the hub
client's bars turn into, the worker's answers for local references, cached and uncached hub ids
offline, and the "not cached" detection that makes a job say "downloading" before
``from_pretrained`` starts fetching. A cached hub id is built in the hub client's own cache
layout (``models--owner--name/refs/main`` naming a snapshot folder; plain files in place of the
blob symlinks, which is how the client stores them where symlinks are unavailable); the client
itself then resolves it, and the tiny model in it loads through the hub-id path, offline.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from doodle4d.backend.worker_client import WorkerJob, download_status_text, downloaded_text
from doodle4d.core.models.download import _Reporter, files_to_fetch
from doodle4d.core.models.loading import cached_snapshot, load_model, locate, on_download
from doodle4d.core.worker.protocol import Downloaded
from doodle4d.core.worker.protocol import download_progress as progress_event
from tests.helpers import generate_request, run_to_end

COMMIT = "0123456789abcdef0123456789abcdef01234567"
SD_PARTS = (
    "unet/config.json",
    "vae/config.json",
    "text_encoder/config.json",
    "tokenizer",
    "scheduler/scheduler_config.json",
)
# A file list shaped like the SD 2.1 repos' (written from memory: the hub is not reachable here):
# single-file checkpoints at the top, fp16 copies and pickles beside the safetensors.
SD21_FILES = [
    ".gitattributes",
    "README.md",
    "model_index.json",
    "v2-1_512-ema-pruned.ckpt",
    "v2-1_512-ema-pruned.safetensors",
    "v2-1_512-nonema-pruned.safetensors",
    "feature_extractor/preprocessor_config.json",
    "scheduler/scheduler_config.json",
    "text_encoder/config.json",
    "text_encoder/model.fp16.safetensors",
    "text_encoder/model.safetensors",
    "text_encoder/pytorch_model.bin",
    "tokenizer/merges.txt",
    "tokenizer/special_tokens_map.json",
    "tokenizer/tokenizer_config.json",
    "tokenizer/vocab.json",
    "unet/config.json",
    "unet/diffusion_pytorch_model.bin",
    "unet/diffusion_pytorch_model.fp16.safetensors",
    "unet/diffusion_pytorch_model.safetensors",
    "vae/config.json",
    "vae/diffusion_pytorch_model.fp16.bin",
    "vae/diffusion_pytorch_model.safetensors",
]


def cache_entry(
    cache: Path, repo: str, files: dict[str, bytes] | None = None, copy: Path | None = None
) -> Path:
    """A hub id in the hub client's cache layout, holding ``files`` or a copy of a folder."""
    storage = cache / f"models--{repo.replace('/', '--')}"
    (storage / "refs").mkdir(parents=True)
    (storage / "refs" / "main").write_text(COMMIT)
    snapshot = storage / "snapshots" / COMMIT
    if copy is not None:
        shutil.copytree(copy, snapshot)
    for name, data in (files or {}).items():
        (snapshot / name).parent.mkdir(parents=True, exist_ok=True)
        (snapshot / name).write_bytes(data)
    return snapshot


def sd_files(weights: bool = True) -> dict[str, bytes]:
    files = {part if "." in part else f"{part}/vocab.json": b"{}" for part in SD_PARTS}
    if weights:
        files.update({f"{folder}/weights.safetensors": b"" for folder in ("unet", "vae", "text_encoder")})
    return files


# --- What a download fetches ------------------------------------------------------------------------
def test_a_pipeline_repo_fetches_its_components_plain_safetensors_only():
    assert files_to_fetch(SD21_FILES) == [
        "feature_extractor/preprocessor_config.json",
        "model_index.json",
        "scheduler/scheduler_config.json",
        "text_encoder/config.json",
        "text_encoder/model.safetensors",
        "tokenizer/merges.txt",
        "tokenizer/special_tokens_map.json",
        "tokenizer/tokenizer_config.json",
        "tokenizer/vocab.json",
        "unet/config.json",
        "unet/diffusion_pytorch_model.safetensors",
        "vae/config.json",
        "vae/diffusion_pytorch_model.safetensors",
    ]


def test_pickles_only_where_a_component_has_no_safetensors_and_shards_stay_together():
    names = [
        "model_index.json",
        "unet/config.json",
        "unet/diffusion_pytorch_model.bin",
        "unet/diffusion_pytorch_model.fp16.bin",
        "text_encoder/config.json",
        "text_encoder/model.safetensors.index.json",
        "text_encoder/model-00001-of-00002.safetensors",
        "text_encoder/model-00002-of-00002.safetensors",
        "text_encoder/flax_model.msgpack",
    ]
    assert files_to_fetch(names) == [
        "model_index.json",
        "text_encoder/config.json",
        "text_encoder/model-00001-of-00002.safetensors",
        "text_encoder/model-00002-of-00002.safetensors",
        "text_encoder/model.safetensors.index.json",
        "unet/config.json",
        "unet/diffusion_pytorch_model.bin",
    ]


def test_a_model_repo_without_model_index_fetches_its_top_level():
    names = [
        "README.md",
        "config.json",
        "diffusion_pytorch_model.safetensors",
        "taesd_encoder.pth",
        "images/a.png",
    ]
    assert files_to_fetch(names) == ["config.json", "diffusion_pytorch_model.safetensors"]


# --- Progress, as the hub client's bars report it and as the status line says it ------------------
def test_the_hub_clients_byte_bars_become_progress_events(monkeypatch):
    import doodle4d.core.models.download as download_module

    monkeypatch.setattr(download_module, "REPORT_EVERY_S", 0.0)
    events: list = []

    def step(model: str, k: int, n: int, **fields) -> None:  # as the worker turns each step into a message
        events.append(progress_event(model, k, n, **fields))

    reporter = _Reporter("owner/name", 1, 2, step, bytes_total=1000)
    bar_class = reporter.bar_class()
    files = bar_class(total=3, desc="Fetching 3 files")
    with bar_class(total=1000, unit="B", unit_scale=True, name="ignored by a plain tqdm") as bar:
        bar.update(400)
        files.update(1)
        bar.update(600)
    last = events[-1]
    assert last.kind == "progress" and last.stage == "download"
    assert (last.iteration, last.total, last.model) == (1, 2, "owner/name")
    assert (last.bytes, last.bytes_total, last.files, last.files_total) == (1000, 1000, 1, 3)
    assert [e.bytes for e in events] == [400, 400, 1000]
    assert download_status_text(last) == "downloading owner/name (model 1 of 2): 1.0 kB of 1.0 kB"


def test_status_lines_say_what_is_happening():
    assert download_status_text(progress_event("a/b", 0, 0, what="Stable Diffusion")) == "downloading a/b …"
    assert download_status_text(
        progress_event("a/b", 2, 2, bytes=1_200_000_000, bytes_total=4_900_000_000)
    ) == ("downloading a/b (model 2 of 2): 1.2 GB of 4.9 GB")
    assert (
        download_status_text(progress_event("/m", 1, 2, status="local")) == "/m (model 1 of 2): already local"
    )
    assert downloaded_text(Downloaded(models=[])).startswith("No models to download")
    done = Downloaded(models=[{"model": "a/b", "status": "downloaded"}, {"model": "/m", "status": "cached"}])
    assert downloaded_text(done) == "Models ready: a/b (downloaded), /m (already in the models folder)."


# --- "Not cached" detection and the notice before a fetch ------------------------------------------
def test_cached_means_the_snapshot_holds_every_part_with_its_weights(tmp_path):
    cache = tmp_path / "cache"
    assert cached_snapshot("nobody/uncached", SD_PARTS, cache_dir=cache) is None
    snapshot = cache_entry(cache, "owner/complete", sd_files())
    assert cached_snapshot("owner/complete", SD_PARTS, cache_dir=cache) == snapshot
    cache_entry(cache, "owner/stopped-half-way", sd_files(weights=False))
    assert cached_snapshot("owner/stopped-half-way", SD_PARTS, cache_dir=cache) is None
    cache_entry(cache, "owner/no-unet", {k: v for k, v in sd_files().items() if not k.startswith("unet")})
    assert cached_snapshot("owner/no-unet", SD_PARTS, cache_dir=cache) is None
    cache_entry(cache, "owner/taesd", {"config.json": b"{}", "diffusion_pytorch_model.safetensors": b""})
    assert cached_snapshot("owner/taesd", ("config.json",), cache_dir=cache) is not None


def test_a_job_is_told_before_an_uncached_hub_model_is_fetched(tmp_path, monkeypatch):
    """The listener hears (what, id) before the loader runs, for an uncached id only, and never
    for a local folder or while the hub client is offline. (The loader here records when it is
    called; fetching for real needs the hub.)"""
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    cache_entry(tmp_path / "cache", "owner/cached", sd_files())
    (tmp_path / "folder").mkdir()
    events: list[tuple] = []
    on_download(lambda what, ref: events.append(("download", what, ref)))
    try:

        def load(source):
            events.append(("load", source.ref))

        for ref, parts in (
            ("nobody/uncached", SD_PARTS),
            ("owner/cached", SD_PARTS),
            (str(tmp_path / "folder"), ()),
        ):
            load_model(locate(ref, "Stable Diffusion", "x/y", parts=parts), "SD", load)
        monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
        load_model(locate("nobody/uncached", "Stable Diffusion", "x/y", parts=SD_PARTS), "SD", load)
    finally:
        on_download(None)
    assert events == [
        ("download", "SD", "nobody/uncached"),
        ("load", "nobody/uncached"),
        ("load", "owner/cached"),
        ("load", str(tmp_path / "folder")),
        ("load", "nobody/uncached"),
    ]


# --- The worker's download request, offline ---------------------------------------------------------
def download(tmp_path: Path, models: list[str], **env: str) -> list:
    env = {"HF_HUB_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1", **env}
    return run_to_end(WorkerJob(sys.executable, {"type": "download", "models": models}, env), timeout=120)


@pytest.mark.slow
def test_local_folders_and_files_are_already_there(tmp_path):
    (tmp_path / "sd").mkdir()
    (tmp_path / "video.safetensors").write_bytes(b"")
    seen = download(tmp_path, [str(tmp_path / "sd"), str(tmp_path / "video.safetensors")])
    assert [m.kind for m in seen] == ["progress", "progress", "downloaded", "exit"], seen
    assert [entry["status"] for entry in seen[-2].models] == ["local", "local"]
    assert [(m.iteration, m.total, m.stage) for m in seen[:2]] == [
        (1, 2, "download"),
        (2, 2, "download"),
    ]


@pytest.mark.slow
def test_an_uncached_hub_id_offline_fails_in_one_sentence_and_a_cached_one_is_there(tmp_path):
    seen = download(tmp_path, ["nobody/doodle4d-not-cached"])
    error = next(m for m in seen if m.kind == "error").message
    assert error.startswith(
        "The model 'nobody/doodle4d-not-cached' is not in the models folder and downloads are off"
    )
    assert "\n" not in error and seen[-1].code == 1
    snapshot = cache_entry(tmp_path / "cache", "owner/cached", sd_files())
    seen = download(tmp_path, ["owner/cached"])
    entry = {"model": "owner/cached", "status": "cached", "path": str(snapshot)}
    assert seen[-2] == Downloaded(models=[entry])
    seen = download(tmp_path, ["not a model"])
    error = next(m for m in seen if m.kind == "error").message
    assert error == (
        "The model 'not a model' is neither a local folder or file nor a hub id (owner/name): "
        "fix it in the panel."
    )


# --- A job's model through the hub-id path --------------------------------------------------------
@pytest.mark.models
def test_a_cached_hub_id_loads_offline_through_the_hub_path(tmp_path, tiny_sd_eps):
    cache_entry(tmp_path / "cache", "test-owner/tiny-sd", copy=tiny_sd_eps)
    env = {"HF_HUB_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1"}
    seen = run_to_end(WorkerJob(sys.executable, generate_request(Path("test-owner/tiny-sd"), 2), env))
    assert [m.kind for m in seen] == ["ready", "progress", "progress", "result", "exit"], seen[-2:]
    assert all(m.stage != "download" for m in seen if m.kind == "progress")


@pytest.fixture
def empty_hub():
    """A local HTTP server that answers every request 404, as the hub does for a repo it has not:
    the hub client's "not found" at once (an unreachable endpoint would cost its retries, about
    half a minute of waiting)."""
    import http.server
    import threading

    class NotFound(http.server.BaseHTTPRequestHandler):
        def _answer(self) -> None:
            body = b'{"error": "Repository not found"}'
            self.send_response(404)
            self.send_header("Content-Type", "application/json")
            self.send_header("X-Error-Code", "RepoNotFound")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        do_GET = do_HEAD = do_POST = _answer

        def log_message(self, *args) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), NotFound)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.slow
def test_a_job_with_an_uncached_hub_model_says_downloading_before_it_fetches(tmp_path, empty_hub):
    """Online (a local server that knows no model stands in for the hub, so nothing is fetched):
    the first progress event names the model being downloaded, then the fetch fails in one
    sentence."""
    env = {
        "HF_HUB_CACHE": str(tmp_path / "cache"),
        "HF_HUB_OFFLINE": "0",
        "HF_ENDPOINT": empty_hub,
    }
    seen = run_to_end(WorkerJob(sys.executable, generate_request(Path("nobody/not-cached"), 2), env))
    kinds = [m.kind for m in seen]
    assert kinds == ["ready", "progress", "error", "exit"], seen
    notice = seen[1]
    assert (notice.stage, notice.model, notice.what) == (
        "download",
        "nobody/not-cached",
        "Stable Diffusion",
    )
    assert download_status_text(notice) == "downloading nobody/not-cached …"
    assert "could not be fetched" in seen[2].message and "\n" not in seen[2].message
