"""bench/evaluation.py with tiny random CLIP, X-CLIP and LLaVA models (real transformers classes,
saved with save_pretrained and loaded back through the loaders, the path a hub id takes).

The tiny models' scores mean nothing; the tests check the formulas against hand computations,
determinism, the batch-folder tables and the user-facing errors. The VLM test runs the real chat
template, processor (image-token expansion) and ``generate`` of a tiny LLaVA; its random reply is
unparseable, so a second run scripts the generated tokens to check decoding and parsing too.
"""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench import evaluation
from doodle4d.core.document.sketch import SketchDocument
from doodle4d.core.errors import Doodle4DError
from tests.helpers import ROOT
from tests.tiny_eval_models import (
    byte_tokenizer,
    clip_image_processor,
    tiny_configs,
)

CHAT_TEMPLATE = (
    "{% for m in messages %}<s>{{ m['role'] }}: "
    "{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<image>{% else %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}\n"
    "{% endfor %}{% if add_generation_prompt %}assistant: {% endif %}"
)


@pytest.fixture(scope="module")
def quiet():
    import transformers

    before = transformers.logging.get_verbosity()
    transformers.logging.set_verbosity_error()
    yield
    transformers.logging.set_verbosity(before)


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory, quiet) -> Path:
    """A tiny LLaVA (CLIP vision tower + 2-layer Llama, byte-level tokenizer) with a LlavaProcessor
    and a chat template."""
    from transformers import (
        CLIPVisionConfig,
        LlamaConfig,
        LlavaConfig,
        LlavaForConditionalGeneration,
        LlavaProcessor,
    )

    folder = tmp_path_factory.mktemp("tiny-vlm")
    tokenizer = byte_tokenizer()
    text, vision = tiny_configs(tokenizer)
    text.update(num_key_value_heads=2, max_position_embeddings=1024)
    config = LlavaConfig(
        vision_config=CLIPVisionConfig(**vision),
        text_config=LlamaConfig(**text),
        image_token_index=tokenizer.convert_tokens_to_ids("<image>"),
        vision_feature_layer=-1,
        vision_feature_select_strategy="default",
    )
    torch.manual_seed(2)
    LlavaForConditionalGeneration(config).save_pretrained(folder)
    LlavaProcessor(
        image_processor=clip_image_processor(),
        tokenizer=tokenizer,
        chat_template=CHAT_TEMPLATE,
        patch_size=8,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,
    ).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def clip(tiny_clip):
    return evaluation.load_clip(str(tiny_clip))


def _strokes(seed: int, n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(seed)
    start = rng.normal(size=(n, 1, 3)) * 0.15
    return start + np.cumsum(rng.normal(size=(n, 4, 3)) * 0.05, axis=1)


@pytest.fixture
def batch_folder(tmp_path) -> Path:
    out = tmp_path / "OUT"
    still = _strokes(0)
    SketchDocument(still, prompt="a cat").save(out / "a-cat" / "sketch.json")
    moving = _strokes(1)
    wobble = np.sin(np.linspace(0, np.pi, 5))[:, None, None, None] * np.array([0.03, 0.0, 0.02])
    SketchDocument(
        moving, frames=moving[None] + wobble, prompt="a horse", motion_prompt="a horse gallops"
    ).save(out / "a-horse" / "sketch.json")
    (out / "summary.json").write_text("{}")
    return out


# --------------------------------------------------------------------------------------- formulas


@pytest.mark.models
def test_clip_t2i_is_the_cosine_of_the_models_own_embeddings(clip):
    model, processor = clip
    images = torch.rand(3, 3, 40, 48, generator=torch.Generator().manual_seed(0))
    texts = ["a cat", "a front view of a cat", "a horse running"]
    scores = evaluation.clip_text_image_scores(images, texts, model, processor)
    pil = [
        __import__("PIL.Image").Image.fromarray((x.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
        for x in images
    ]
    with torch.no_grad():
        pixels = processor(images=pil, return_tensors="pt")["pixel_values"]
        tokens = processor(text=texts, padding=True, return_tensors="pt")
        f_i = evaluation._pooled(model.get_image_features(pixel_values=pixels))
        f_t = evaluation._pooled(model.get_text_features(**tokens))
    expected = torch.nn.functional.cosine_similarity(f_i, f_t, dim=-1)
    assert scores.shape == (3,)
    torch.testing.assert_close(scores, expected, atol=1e-5, rtol=1e-5)
    one = evaluation.clip_text_image_scores(images, ["a cat"], model, processor)  # one text for all
    torch.testing.assert_close(one[0], expected[0], atol=1e-5, rtol=1e-5)
    with pytest.raises(Doodle4DError, match="one text or one per image"):
        evaluation.clip_text_image_scores(images, ["a", "b"], model, processor)


@pytest.mark.models
def test_clip_i2i_is_the_mean_cosine_to_the_reference(clip):
    model, processor = clip
    gen = torch.Generator().manual_seed(1)
    reference, frames = torch.rand(3, 32, 32, generator=gen), torch.rand(4, 3, 32, 32, generator=gen)
    e = evaluation.clip_image_embeddings(torch.cat([reference[None], frames]), model, processor)
    expected = float(torch.stack([torch.dot(e[0], e[k]) for k in range(1, 5)]).mean())
    assert evaluation.clip_image_image_score(reference, frames, model, processor) == pytest.approx(
        expected, abs=1e-6
    )
    assert evaluation.clip_image_image_score(reference, reference[None], model, processor) == pytest.approx(
        1, abs=1e-5
    )


@pytest.mark.models
def test_xclip_score_is_the_unscaled_video_text_cosine(tiny_xclip):
    model, processor = evaluation.load_xclip(str(tiny_xclip))
    frames = torch.rand(7, 3, 40, 40, generator=torch.Generator().manual_seed(2))
    score = evaluation.xclip_video_text_score(frames, "a horse gallops", model, processor)
    assert evaluation.sample_frames(7, 4) == [0, 2, 4, 6]
    video = processor(videos=[evaluation.to_pil(frames[[0, 2, 4, 6]])], return_tensors="pt")["pixel_values"]
    tokens = processor(text=["a horse gallops"], padding=True, return_tensors="pt")
    with torch.no_grad():
        out = model(**tokens, pixel_values=video.reshape(1, 4, 3, 32, 32))
        expected = float(out.logits_per_video[0, 0] / model.logit_scale.exp())
    assert score == pytest.approx(expected, abs=1e-5)
    assert -1 <= score <= 1
    assert evaluation.xclip_video_text_score(frames, "a horse gallops", model, processor) == score


# -------------------------------------------------------------------------------------------- VLM


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("Content Completeness: 4.25\nDetail Diversity: 3.5\nSketch Abstraction: 4", (4.25, 3.5, 4.0)),
        (
            "**Content Completeness**: 4.257/5\n**Detail Diversity:** 0.5\n**Sketch Abstraction** = 7",
            (4.26, 1, 5),
        ),
        ('{"completeness": 2.1, "diversity": 3.0, "abstraction": 4.9}', (2.1, 3.0, 4.9)),
        (
            "Content Completeness (1.00-5.00)\nScore 3.75. Detail diversity is rich, 4.5 out of 5.",
            (3.75, 4.5, math.nan),
        ),
        ("completeness: 1.5 ... on reflection, Content Completeness: 2.5", (2.5, math.nan, math.nan)),
        ("I cannot rate this image.", (math.nan, math.nan, math.nan)),
    ],
)
def test_rubric_parser(text, expected):
    got = evaluation.parse_rubric(text)
    for key, value in zip(evaluation.RUBRIC_KEYS, expected, strict=True):
        assert (math.isnan(got[key]) and math.isnan(value)) or got[key] == pytest.approx(value), (key, got)


@pytest.mark.models
def test_vlm_rubric_through_a_tiny_llava_and_its_chat_template(tiny_vlm, monkeypatch):
    model, processor = evaluation.load_vlm(str(tiny_vlm))
    template = {**evaluation.RUBRIC_TEMPLATE, "max_new_tokens": 4}
    image = evaluation.to_pil(torch.ones(1, 3, 40, 40))[0]
    first = evaluation.vlm_rubric(image, "a cat", model, processor, template)
    again = evaluation.vlm_rubric(image, "a cat", model, processor, template)
    assert set(first) == {*evaluation.RUBRIC_KEYS, "total", "raw"}
    assert first["raw"] == again["raw"]  # greedy decoding: deterministic
    assert all(math.isnan(first[k]) or 1 <= first[k] <= 5 for k in evaluation.RUBRIC_KEYS)

    seen = {}
    reply = "Content Completeness: 4.5\nDetail Diversity: 3.25\nSketch Abstraction: 6"
    real_generate = model.generate

    def scripted(**inputs):
        out = real_generate(**inputs)  # the real path runs; its tokens are replaced by the script
        seen["prompt"] = processor.batch_decode(inputs["input_ids"])[0]
        seen["images"] = int((inputs["input_ids"] == model.config.image_token_index).sum())
        ids = processor.tokenizer(reply, add_special_tokens=False, return_tensors="pt")["input_ids"]
        return torch.cat([out[:, : inputs["input_ids"].shape[1]], ids], 1)

    monkeypatch.setattr(model, "generate", scripted)
    rated = evaluation.vlm_rubric(image, "a cat", model, processor, template)
    assert "line sketch of: a cat." in seen["prompt"] and "Sketch Abstraction: X.XX" in seen["prompt"]
    assert seen["prompt"].startswith("<s>system: You are an art critic") and seen["prompt"].endswith(
        "assistant: "
    )
    assert seen["images"] == (32 // 8) ** 2  # the processor expanded <image> to one token per patch
    assert (rated["completeness"], rated["diversity"], rated["abstraction"]) == (4.5, 3.25, 5.0)
    assert rated["total"] == pytest.approx(12.75)


# ---------------------------------------------------------------------------------------- folders


@pytest.mark.models
def test_evaluate_folder_writes_one_row_per_prompt_and_view(batch_folder, clip, tiny_xclip, tmp_path):
    xclip = evaluation.load_xclip(str(tiny_xclip))
    rows = evaluation.evaluate_folder(batch_folder, clip=clip, xclip=xclip, size=64)
    assert [(r["slug"], r["view"]) for r in rows] == [
        (slug, view) for slug in ("a-cat", "a-horse") for view in evaluation.EVAL_VIEWS
    ]
    assert all(math.isfinite(r["clip_t2i"]) and -1 <= r["clip_t2i"] <= 1 for r in rows)
    moving = {r["view"]: r for r in rows if r["slug"] == "a-horse"}
    for view in ("front", "right"):
        assert math.isfinite(moving[view]["clip_i2i"]) and math.isfinite(moving[view]["xclip"])
    assert all(math.isnan(moving[v]["clip_i2i"]) for v in ("left", "back"))
    assert all(math.isnan(r["clip_i2i"]) and math.isnan(r["xclip"]) for r in rows if r["slug"] == "a-cat")

    again = evaluation.evaluate_folder(batch_folder, clip=clip, xclip=xclip, size=64)
    assert [{k: v for k, v in r.items() if isinstance(v, str) or math.isfinite(v)} for r in rows] == [
        {k: v for k, v in r.items() if isinstance(v, str) or math.isfinite(v)} for r in again
    ]

    csv_path, md_path = evaluation.write_tables(rows, tmp_path / "tables")
    table = list(csv.DictReader(csv_path.open()))
    assert len(table) == 8 and tuple(table[0]) == evaluation.COLUMNS
    assert table[0]["prompt"] == "a cat" and table[0]["clip_i2i"] == ""
    assert float(table[4]["clip_t2i"]) == pytest.approx(rows[4]["clip_t2i"], abs=1e-4)
    md = md_path.read_text().splitlines()
    assert md[0].startswith("| slug | prompt | view | clip_t2i")
    assert len(md) == 2 + 8 + 1 + 4  # header, rows, mean, one mean per view
    mean = float(md[10].split("|")[4])
    assert mean == pytest.approx(np.mean([r["clip_t2i"] for r in rows]), abs=1e-4)


@pytest.mark.models
def test_cli_writes_tables_and_prints_one_json_line(batch_folder, tiny_clip, tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "bench.eval",
            str(batch_folder),
            "--clip",
            str(tiny_clip),
            "--size",
            "48",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,  # python -m bench.eval, from the repository root
        env={"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "PATH": "/usr/bin:/bin"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = __import__("json").loads(lines[0])
    assert summary["rows"] == 8 and math.isfinite(summary["mean"]["clip_t2i"])
    assert summary["mean"]["xclip"] is None and set(summary["per_view"]) == set(evaluation.EVAL_VIEWS)
    assert (batch_folder / "metrics.csv").is_file() and (batch_folder / "metrics.md").is_file()


# ----------------------------------------------------------------------------------------- errors


@pytest.mark.models
def test_missing_folder_and_folder_without_sketches(tmp_path, clip):
    with pytest.raises(Doodle4DError, match="There is no folder"):
        evaluation.evaluate_folder(tmp_path / "nowhere", clip=clip)
    (tmp_path / "empty" / "a-cat").mkdir(parents=True)
    with pytest.raises(Doodle4DError, match="holds no <name>/sketch.json"):
        evaluation.evaluate_folder(tmp_path / "empty", clip=clip)


@pytest.mark.parametrize("loader", [evaluation.load_clip, evaluation.load_xclip, evaluation.load_vlm])
def test_unknown_hub_id_offline_says_how_to_get_it(offline, loader):
    with pytest.raises(
        Doodle4DError, match=r"could not be fetched.*hf download nobody/no-such-model.*local folder"
    ):
        loader("nobody/no-such-model")


def test_bad_references(tmp_path, quiet):
    with pytest.raises(Doodle4DError, match="No CLIP model is set"):
        evaluation.load_clip("  ")
    with pytest.raises(Doodle4DError, match="does not exist"):
        evaluation.load_clip(str(tmp_path / "no" / "such" / "folder"))
    with pytest.raises(Doodle4DError, match="does not hold a X-CLIP model"):
        evaluation.load_xclip(str(tmp_path))


@pytest.mark.models
def test_evaluate_folder_with_a_vlm_fills_the_rubric_columns(batch_folder, clip, tiny_vlm):
    vlm = evaluation.load_vlm(str(tiny_vlm))
    rubric = {**evaluation.RUBRIC_TEMPLATE, "max_new_tokens": 2}
    rows = evaluation.evaluate_folder(
        batch_folder, clip=clip, vlm=vlm, size=48, views=("front",), rubric=rubric
    )
    assert [r["slug"] for r in rows] == ["a-cat", "a-horse"]
    assert all(isinstance(r["vlm_raw"], str) and "vlm_total" in r for r in rows)
    assert math.isnan(rows[1]["xclip"]) and math.isfinite(rows[1]["clip_i2i"])  # no X-CLIP given
