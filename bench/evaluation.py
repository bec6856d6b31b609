"""The paper's evaluation (§4 and the supplement's "Improved Evaluation Framework").

Every score here is computed on 2D projections of a 3D sketch, rendered with the project's own
cameras and rasterizer (black strokes on white, as Stage I renders them):

* **CLIP (T2I)** per view (Table 1): the cosine similarity between the CLIP embedding of the
  prompt and that of the sketch seen from the view,
  ``s_T2I(v) = <f_T(y), f_I(x_v)> / (‖f_T(y)‖ ‖f_I(x_v)‖)``. Plain, **unscaled** cosines in [-1, 1]
  (the paper's 0.31 are such values; LiveSketch's "CLIP score" is not multiplied by 100).
* **CLIP (I2I)** per motion view (Table 2, "sketch-to-video consistency"): "the average cosine
  similarity between video frames and input sketches", i.e. with ``x_v`` the static sketch (the
  Stage I result, ``control_points``) and ``x_v^k`` frame ``k`` of the animation seen from ``v``,
  ``s_I2I(v) = 1/K Σ_k cos(f_I(x_v), f_I(x_v^k))`` over all K frames.
* **X-CLIP** per motion view (Table 2, "text-to-video consistency"): X-CLIP's video embedding of
  the K frames against its (video-conditioned) text embedding of the motion prompt,
  ``s_X(v) = cos(g_V(x_v^1..K), g_T(y_m | x_v^1..K))``, unscaled, i.e. X-CLIP's
  ``logits_per_video / logit_scale.exp()``. X-CLIP's temporal transformer has a fixed number of
  frame positions (8 for ``microsoft/xclip-base-patch32``), so K frames are sampled uniformly to it.
* **VLM rubric** (supplement): a vision-language model rates one projection on Content
  Completeness, Detail Diversity and Sketch Abstraction, each 1.00 to 5.00 with two decimals; the
  total is their sum (3.00 to 15.00). The paper uses Qwen2-VL-7B; the default here is its 2B
  sibling :data:`DEFAULT_VLM` so it runs on a laptop (pass the 7B id to match the paper).

transformers is imported inside the functions only, so this module (and the extension) loads
without it. Model references are hub ids (fetched and cached by huggingface_hub, which honours
``HF_HUB_OFFLINE`` and ``HF_HOME``) or local folders written by ``save_pretrained``.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from doodle4d.core.geometry.cameras import MOTION_VIEWS, CameraSettings, canonical_cameras
from doodle4d.core.models.loading import load_model, locate
from doodle4d.core.render.raster import RasterSettings, render

DEFAULT_CLIP = "openai/clip-vit-base-patch32"
DEFAULT_XCLIP = "microsoft/xclip-base-patch32"
# Same family as the paper's Qwen2-VL-7B, a quarter of its size (≈ 4.4 GB in bf16, runs on CPU).
DEFAULT_VLM = "Qwen/Qwen2-VL-2B-Instruct"

EVAL_VIEWS: tuple[str, ...] = ("front", "left", "right", "back")  # the paper's four views (Table 1)
RUBRIC_KEYS: tuple[str, ...] = ("completeness", "diversity", "abstraction")

# The rubric prompt, as data. ``{prompt}`` is replaced by the sketch's text prompt. ``labels`` are
# what the parser looks for in the reply (first the full name, then the short one).
RUBRIC_TEMPLATE: dict[str, Any] = {
    "system": (
        "You are an art critic who evaluates line sketches. You answer with scores only, "
        "each a number from 1.00 to 5.00 with two decimals."
    ),
    "user": (
        "The image is a black-and-white line sketch of: {prompt}.\n"
        "Rate it on three dimensions, each from 1.00 to 5.00 with two decimals:\n"
        "1. Content Completeness: how comprehensively the sketch captures the overall structure and "
        "essential elements of the subject, from significant omissions (1.00) to a fully detailed "
        "representation (5.00).\n"
        "2. Detail Diversity: the richness and variety of artistic elements, from monotonous "
        "execution (1.00) to intricate, varied detailing (5.00).\n"
        "3. Sketch Abstraction: the balance between abstraction and recognition; low scores for "
        "overly simplified or unnecessarily complex drawings, high scores for an optimal balance of "
        "abstract expression that stays recognisable.\n"
        "Answer in exactly this format and nothing else:\n"
        "Content Completeness: X.XX\nDetail Diversity: X.XX\nSketch Abstraction: X.XX"
    ),
    "labels": {
        "completeness": ["content completeness", "completeness"],
        "diversity": ["detail diversity", "diversity"],
        "abstraction": ["sketch abstraction", "abstraction"],
    },
    "max_new_tokens": 64,
}

COLUMNS: tuple[str, ...] = (
    "slug",
    "prompt",
    "view",
    "clip_t2i",
    "clip_i2i",
    "xclip",
    "vlm_completeness",
    "vlm_diversity",
    "vlm_abstraction",
    "vlm_total",
)
METRIC_COLUMNS: tuple[str, ...] = COLUMNS[3:]


# ----------------------------------------------------------------------------------------- helpers


def _device_of(model: torch.nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


def _dtype_of(model: torch.nn.Module) -> torch.dtype:
    try:
        return next(model.parameters()).dtype
    except StopIteration:
        return torch.float32


def to_pil(images: torch.Tensor) -> list[Any]:
    """(B, 3, H, W) floats in [0, 1] → B RGB ``PIL.Image`` (8 bit), what the processors take."""
    from PIL import Image

    if images.ndim != 4 or images.shape[1] != 3:
        raise Doodle4DError(f"Expected images of shape (B, 3, H, W), not {tuple(images.shape)}.")
    array = (images.detach().float().clamp(0, 1).cpu() * 255).round().to(torch.uint8)
    return [Image.fromarray(x.permute(1, 2, 0).numpy()) for x in array]


def _pooled(output: Any) -> torch.Tensor:
    """``get_*_features`` return a tensor in transformers 4 and a ``BaseModelOutputWithPooling``
    whose ``pooler_output`` is the projected embedding in transformers 5."""
    return output if isinstance(output, torch.Tensor) else output.pooler_output


def _normalise(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def _move(inputs: Any, model: torch.nn.Module) -> dict[str, torch.Tensor]:
    device, dtype = _device_of(model), _dtype_of(model)
    moved = {}
    for key, value in inputs.items():
        if isinstance(value, torch.Tensor):
            value = value.to(device, dtype) if value.is_floating_point() else value.to(device)
        moved[key] = value
    return moved


# ------------------------------------------------------------------------------------------- CLIP


@torch.no_grad()
def clip_image_embeddings(images: torch.Tensor, model: Any, processor: Any) -> torch.Tensor:
    """Unit-norm CLIP image embeddings ``f_I(x) / ‖f_I(x)‖`` of (B, 3, H, W) images in [0, 1];
    the processor resizes, centre-crops and normalises them as for any photo. Returns (B, D)."""
    inputs = _move(processor(images=to_pil(images), return_tensors="pt"), model)
    return _normalise(_pooled(model.get_image_features(pixel_values=inputs["pixel_values"])).float())


@torch.no_grad()
def clip_text_embeddings(texts: Sequence[str], model: Any, processor: Any) -> torch.Tensor:
    """Unit-norm CLIP text embeddings ``f_T(y) / ‖f_T(y)‖`` (prompts longer than the text
    encoder's context, 77 tokens for OpenAI CLIP, are truncated). Returns (T, D)."""
    inputs = _move(processor(text=list(texts), padding=True, truncation=True, return_tensors="pt"), model)
    features = model.get_text_features(
        input_ids=inputs["input_ids"], attention_mask=inputs.get("attention_mask")
    )
    return _normalise(_pooled(features).float())


def clip_text_image_scores(
    images: torch.Tensor, texts: Sequence[str], model: Any, processor: Any
) -> torch.Tensor:
    """CLIP (T2I): ``s_v = cos(f_T(y_v), f_I(x_v))`` for each of V images, (V,) on the CPU.

    ``images``: (V, 3, H, W) in [0, 1]; ``texts``: one text for all images, or one per image.
    Unscaled cosine similarity (not ×100, not CLIP's ``logit_scale``), as the paper reports it.
    """
    if len(texts) not in (1, len(images)):
        raise Doodle4DError(f"Give one text or one per image: {len(texts)} texts for {len(images)} images.")
    image = clip_image_embeddings(images, model, processor)
    text = clip_text_embeddings(texts, model, processor)
    return (image * text).sum(-1).cpu()


def clip_image_image_score(
    reference: torch.Tensor, frames: torch.Tensor, model: Any, processor: Any
) -> float:
    """CLIP (I2I): ``1/K Σ_k cos(f_I(x), f_I(x^k))``, the mean cosine similarity between the
    reference image ``x`` ((3, H, W) or (1, 3, H, W): the static sketch in one view) and each of
    the K ``frames`` ((K, 3, H, W): the animation in the same view), as the paper describes it
    ("average cosine similarity between video frames and input sketches")."""
    if reference.ndim == 3:
        reference = reference[None]
    embeddings = clip_image_embeddings(torch.cat([reference, frames]), model, processor)
    return float((embeddings[1:] @ embeddings[0]).mean())


# ----------------------------------------------------------------------------------------- X-CLIP


def sample_frames(num_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread uniformly over ``num_frames`` (repeats when there are fewer):
    ``round(i (K - 1) / (count - 1))``."""
    if count == 1:
        return [0]
    return [int(round(x)) for x in np.linspace(0, num_frames - 1, count)]


@torch.no_grad()
def xclip_video_text_score(frames: torch.Tensor, text: str, model: Any, processor: Any) -> float:
    """X-CLIP: ``cos(g_V(video), g_T(text | video))`` for one video of (K, 3, H, W) frames in [0, 1].

    X-CLIP conditions the text embedding on the video (its prompt generator) and normalises both;
    this is ``logits_per_video / logit_scale.exp()``, unscaled. The K frames are resampled
    uniformly (:func:`sample_frames`) to the model's ``vision_config.num_frames``.
    """
    count = int(model.config.vision_config.num_frames)
    video = frames[sample_frames(len(frames), count)]
    inputs = processor(
        text=[text], videos=[to_pil(video)], padding=True, truncation=True, return_tensors="pt"
    )
    inputs = _move(inputs, model)
    pixels = inputs["pixel_values"]
    if pixels.ndim == 4:  # transformers 5 processes videos as a flat list of images
        pixels = pixels.reshape(1, *pixels.shape)
    out = model(
        input_ids=inputs["input_ids"], attention_mask=inputs.get("attention_mask"), pixel_values=pixels
    )
    return float((out.video_embeds[0] * out.text_embeds[0, 0]).sum())


# -------------------------------------------------------------------------------------------- VLM


_NUMBER = r"(\d+(?:\.\d+)?)"
_RANGE = re.compile(r"\d+(?:\.\d+)?\s*(?:-|–|—|to)\s*\d+(?:\.\d+)?")


def parse_rubric(text: str, labels: dict[str, Sequence[str]] | None = None) -> dict[str, float]:
    """The three rubric scores from a VLM's reply, each clamped to [1, 5] and rounded to two
    decimals; NaN for a score that cannot be found.

    For each key the last ``label: number`` (any of ``: = -``, markdown ``**`` or quotes around the
    label, so JSON replies parse too) wins; failing that, the first number within the 80 characters
    after the last mention of the label, ignoring ranges such as "1.00-5.00" or "1 to 5".
    """
    labels = labels or RUBRIC_TEMPLATE["labels"]
    scores = {}
    for key in RUBRIC_KEYS:
        value = math.nan
        for label in labels.get(key, [key]):
            name = re.escape(label).replace(r"\ ", r"[\s_]+")
            direct = re.findall(rf"{name}[\s*_\"'`]*[:=][\s*_\"'`]*{_NUMBER}", text, flags=re.IGNORECASE)
            if direct:
                value = float(direct[-1])
                break
            mentions = list(re.finditer(name, text, flags=re.IGNORECASE))
            if mentions:
                window = _RANGE.sub(" ", text[mentions[-1].end() : mentions[-1].end() + 80])
                found = re.search(_NUMBER, window)
                if found:
                    value = float(found.group(1))
                    break
        scores[key] = round(min(max(value, 1.0), 5.0), 2) if math.isfinite(value) else math.nan
    return scores


def rubric_messages(prompt: str, template: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The chat (system + user with one image) that asks for the rubric about ``prompt``."""
    template = template or RUBRIC_TEMPLATE
    messages: list[dict[str, Any]] = []
    if template.get("system"):
        messages.append({"role": "system", "content": [{"type": "text", "text": template["system"]}]})
    user = template["user"].format(prompt=prompt)
    messages.append({"role": "user", "content": [{"type": "image"}, {"type": "text", "text": user}]})
    return messages


@torch.no_grad()
def vlm_rubric(
    image: Any, prompt: str, model: Any, processor: Any, template: dict[str, Any] | None = None
) -> dict:
    """Rate one sketch image (a ``PIL.Image``) with a VLM on the supplement's rubric.

    The chat of :func:`rubric_messages` goes through ``processor.apply_chat_template`` (the model's
    own chat template), is decoded greedily (``do_sample=False``, so the result is deterministic)
    for ``template["max_new_tokens"]`` tokens and parsed by :func:`parse_rubric`. Returns
    ``{"completeness", "diversity", "abstraction"}`` in [1, 5] (NaN if unparseable), ``"total"``
    = their sum (NaN if any is NaN) and ``"raw"``, the generated text.
    """
    template = template or RUBRIC_TEMPLATE
    if not getattr(processor, "chat_template", None):
        raise Doodle4DError(
            "This VLM's processor has no chat template; use an instruction-tuned (chat) model."
        )
    text = processor.apply_chat_template(
        rubric_messages(prompt, template), add_generation_prompt=True, tokenize=False
    )
    inputs = _move(processor(images=[image.convert("RGB")], text=[text], return_tensors="pt"), model)
    out = model.generate(**inputs, max_new_tokens=int(template.get("max_new_tokens", 64)), do_sample=False)
    raw = processor.batch_decode(out[:, inputs["input_ids"].shape[1] :], skip_special_tokens=True)[0]
    scores: dict[str, Any] = parse_rubric(raw, template.get("labels"))
    scores["total"] = sum(scores[k] for k in RUBRIC_KEYS)
    scores["raw"] = raw
    return scores


# ---------------------------------------------------------------------------------------- loaders


def _transformers() -> Any:
    try:
        import transformers
    except ImportError as err:
        raise Doodle4DError(
            "The evaluation needs the transformers package: pip install 'doodle4d[models]'."
        ) from err
    return transformers


def _load(ref: str, what: str, default: str, load: Any) -> Any:
    """A transformers model and its processor through the project's one loader (core.models)."""
    source = locate(ref, what, default)
    hint = "point at a save_pretrained folder."
    return load_model(source, what, lambda found: load(found.ref), folder_hint=hint)


def _load_with_processor(ref: str, what: str, default: str, model_class: str, device) -> tuple[Any, Any]:
    """``(model, processor)``: transformers' ``model_class`` in eval mode on ``device`` and its
    AutoProcessor, from a hub id or a ``save_pretrained`` folder."""
    tf = _transformers()

    def load(source: str) -> tuple[Any, Any]:
        model = getattr(tf, model_class).from_pretrained(source).eval().to(device)
        return model, tf.AutoProcessor.from_pretrained(source)

    return _load(ref, what, default, load)


def load_clip(ref: str = DEFAULT_CLIP, device: str | torch.device = "cpu") -> tuple[Any, Any]:
    """``(CLIPModel, CLIPProcessor)`` from a hub id or a ``save_pretrained`` folder, in eval mode."""
    return _load_with_processor(ref, "CLIP", DEFAULT_CLIP, "CLIPModel", device)


def load_xclip(ref: str = DEFAULT_XCLIP, device: str | torch.device = "cpu") -> tuple[Any, Any]:
    """``(XCLIPModel, XCLIPProcessor)`` from a hub id or a ``save_pretrained`` folder."""
    return _load_with_processor(ref, "X-CLIP", DEFAULT_XCLIP, "XCLIPModel", device)


def load_vlm(
    ref: str = DEFAULT_VLM, device: str | torch.device = "cpu", dtype: torch.dtype | None = None
) -> tuple:
    """``(AutoModelForImageTextToText, AutoProcessor)`` of an instruction-tuned VLM (any with a
    chat template), e.g. the default :data:`DEFAULT_VLM` or the paper's Qwen/Qwen2-VL-7B-Instruct.
    ``dtype`` None: bfloat16 on CUDA, float32 elsewhere."""
    tf = _transformers()
    dtype = dtype or (torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32)

    def load(source: str) -> tuple[Any, Any]:
        model = tf.AutoModelForImageTextToText.from_pretrained(source, dtype=dtype)
        return model.eval().to(device), tf.AutoProcessor.from_pretrained(source)

    return _load(ref, "VLM", DEFAULT_VLM, load)


# ---------------------------------------------------------------------------------------- folders


def sketch_files(folder: str | Path) -> list[Path]:
    """The ``<slug>/sketch.json`` files of a batch output folder (or the folder's own sketch.json)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise Doodle4DError(f"There is no folder {folder}; give the batch's output folder.")
    own = folder / "sketch.json"
    found = [own] if own.is_file() else sorted(p for p in folder.glob("*/sketch.json") if p.is_file())
    if not found:
        raise Doodle4DError(f"The folder {folder} holds no <name>/sketch.json; run the batch into it first.")
    return found


def _settings_of(document: SketchDocument, size: int, line_width: float | None) -> tuple:
    """The document's Stage I camera (at ``size``²) and stroke width (a fraction of the image
    height, so the same at every size), so views look as SDS saw them."""
    from doodle4d.core.document.exports import document_camera, document_raster

    camera = document_camera(document, size)
    raster = document_raster(document)
    if line_width is not None:
        raster.line_width = line_width
    return camera, raster


def render_views(
    points: np.ndarray, views: Sequence[str], camera: CameraSettings, raster: RasterSettings
) -> torch.Tensor:
    """(N, 4, 3) → (V, 3, H, W), or (K, N, 4, 3) → (V, K, 3, H, W); black on white in [0, 1]."""
    tensor = torch.as_tensor(points, dtype=torch.float32)
    with torch.no_grad():
        rgb = render(tensor, canonical_cameras(views, camera), raster).rgb()
    if tensor.ndim == 4:
        rgb = rgb.reshape(len(views), tensor.shape[0], 3, camera.height, camera.width)
    return rgb


def evaluate_folder(
    folder: str | Path,
    clip: tuple[Any, Any] | None = None,
    xclip: tuple[Any, Any] | None = None,
    vlm: tuple[Any, Any] | None = None,
    size: int = 224,
    *,
    views: Sequence[str] = EVAL_VIEWS,
    text_template: str = "{prompt}",
    line_width: float | None = None,
    rubric: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Score every sketch of a batch output folder; one row per sketch and view.

    ``clip``, ``xclip``, ``vlm``: ``(model, processor)`` pairs from the loaders; ``clip`` None
    loads :data:`DEFAULT_CLIP`, ``xclip`` / ``vlm`` None skip those metrics. Each view is rendered
    at ``size``² with the sketch's own Stage I camera and stroke width (``line_width`` overrides
    it). ``clip_t2i`` uses ``text_template.format(prompt=..., view=...)`` (default: the prompt, as
    in the paper; e.g. "A {view} view of {prompt}" for view-aware text). For animated sketches the
    rows of the motion views (front and right, the paper's "front" and "side") also hold
    ``clip_i2i`` (static sketch against every frame) and, with ``xclip``, ``xclip`` against the
    motion prompt (the prompt when there is none). With ``vlm`` every view's static projection is
    rated on the rubric (``vlm_*``; ``vlm_raw`` keeps the reply). Missing metrics are NaN.
    """
    files = sketch_files(folder)
    if clip is None:
        clip = load_clip(DEFAULT_CLIP)
    rows: list[dict[str, Any]] = []
    for path in files:
        document = SketchDocument.load(path)
        slug = path.parent.name
        prompt = document.prompt or slug.replace("-", " ")
        camera, raster = _settings_of(document, size, line_width)
        images = render_views(document.control_points, views, camera, raster)
        texts = [text_template.format(prompt=prompt, view=view) for view in views]
        t2i = clip_text_image_scores(images, texts, *clip)
        motion: dict[str, tuple[float, float]] = {}
        if document.frames is not None:
            moving = [v for v in views if v in MOTION_VIEWS]
            if moving:
                videos = render_views(document.frames, moving, camera, raster)
                text = document.motion_prompt or prompt
                for view, video in zip(moving, videos, strict=True):
                    i2i = clip_image_image_score(images[list(views).index(view)], video, *clip)
                    x = xclip_video_text_score(video, text, *xclip) if xclip is not None else math.nan
                    motion[view] = (i2i, x)
        pictures = to_pil(images) if vlm is not None else []
        for i, view in enumerate(views):
            i2i, x = motion.get(view, (math.nan, math.nan))
            row: dict[str, Any] = {"slug": slug, "prompt": prompt, "view": view, "clip_t2i": float(t2i[i])}
            row.update(clip_i2i=i2i, xclip=x)
            if vlm is not None:
                rated = vlm_rubric(pictures[i], prompt, *vlm, template=rubric)
                row.update({f"vlm_{k}": rated[k] for k in RUBRIC_KEYS})
                row.update(vlm_total=rated["total"], vlm_raw=rated["raw"])
            else:
                row.update({column: math.nan for column in METRIC_COLUMNS[3:]})
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------- tables


def json_safe(values: dict[str, float]) -> dict[str, float | None]:
    """Means for a JSON line: six decimals, None where not finite."""
    return {k: (round(v, 6) if math.isfinite(v) else None) for k, v in values.items()}


def means(rows: Iterable[dict[str, Any]]) -> dict[str, float]:
    """Mean of each metric over the rows that have it (NaN where none has)."""
    rows = list(rows)
    out = {}
    for column in METRIC_COLUMNS:
        values = [
            float(r[column])
            for r in rows
            if isinstance(r.get(column), (int, float)) and math.isfinite(r[column])
        ]
        out[column] = float(np.mean(values)) if values else math.nan
    return out


def _cell(value: Any, blank: str, digits: int = 4) -> str:
    if isinstance(value, float):
        return blank if not math.isfinite(value) else f"{value:.{digits}f}"
    return str(value)


def write_tables(rows: Sequence[dict[str, Any]], out_dir: str | Path) -> tuple[Path, Path]:
    """``metrics.csv`` (one line per row, 6 decimals, NaN as an empty cell) and ``metrics.md`` (a
    Markdown table of the same rows, then a **mean** row and one mean row per view, like the
    paper's Table 1 "Average" and per-view lines). Returns both paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / "metrics.csv", out_dir / "metrics.md"
    with csv_path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow([_cell(row.get(c, math.nan), "", 6) for c in COLUMNS])
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows:
        cells = [_cell(row.get(c, math.nan), "–") for c in COLUMNS]
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    summary = [("**mean**", "", "all", means(rows))]
    for view in dict.fromkeys(r["view"] for r in rows):
        summary.append((f"mean ({view})", "", view, means(r for r in rows if r["view"] == view)))
    for slug, prompt, view, mean in summary:
        lines.append(
            "| " + " | ".join([slug, prompt, view, *(_cell(mean[c], "–") for c in METRIC_COLUMNS)]) + " |"
        )
    md_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return csv_path, md_path
