"""The docs: the generated pages are what ``docs/generate.py`` writes from the code and the
benchmarks' results, the README stays short and opens with its two commands, and every relative
link of the README and ``docs/`` leads to a file and heading that exist."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
STALE = "run python docs/generate.py"
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.DOTALL | re.MULTILINE)


def load_generator() -> ModuleType:
    """``docs/generate.py`` by its path: ``docs/`` is a folder of pages, not a package."""
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


generate = load_generator()
# The settings come through the generator, so the one line that imports the project is its own.
InitSettings = next(cls for cls in generate.settings_classes() if cls.__name__ == "InitSettings")


def committed(page: str) -> str:
    return (ROOT / "docs" / page).read_text(encoding="utf-8")


# --- Generated pages -------------------------------------------------------------------------------
def test_the_settings_page_is_what_core_settings_declares():
    assert generate.settings_page() == committed("settings.md"), STALE


def test_the_performance_tables_are_what_bench_results_hold():
    assert generate.performance_page() == committed("performance.md"), STALE


def test_check_mode_passes_on_the_committed_pages():
    assert generate.main(["--check"]) == 0, STALE


def test_a_changed_default_makes_the_settings_page_stale(monkeypatch: pytest.MonkeyPatch):
    names = [field.name for field in dataclasses.fields(InitSettings)]
    defaults = list(InitSettings.__init__.__defaults__)
    defaults[names.index("num_strokes")] = 17
    monkeypatch.setattr(InitSettings.__init__, "__defaults__", tuple(defaults))
    page = generate.settings_page()
    assert page != committed("settings.md")
    assert "| `strokes` | `--strokes` | Strokes | `17` |" in page
    assert "| `num_strokes` | `int` | `17` |" in page


def test_a_changed_result_makes_the_performance_page_stale(tmp_path: Path):
    shutil.copytree(ROOT / "bench" / "results", tmp_path / "bench" / "results")
    (tmp_path / "docs").mkdir()
    shutil.copy(ROOT / "docs" / "performance.md", tmp_path / "docs")
    results = tmp_path / "bench" / "results" / "mesh_speed_cpu.jsonl"
    teapot = re.compile(r'("mesh": "teapot", "faces": 6320, "seconds": )[0-9.]+')
    results.write_text(teapot.sub(r"\g<1>99.04", results.read_text()))
    page = generate.performance_page(tmp_path)
    assert page != committed("performance.md")
    assert "| teapot | 6,320 | 99.0 |" in page


def test_the_prose_around_a_generated_table_stays_as_written(tmp_path: Path):
    shutil.copytree(ROOT / "bench" / "results", tmp_path / "bench" / "results")
    (tmp_path / "docs").mkdir()
    marker = "<!-- generated: bench/results/mesh_speed_cpu.jsonl -->\n"
    page = f"Written by hand.\n{marker}old\n<!-- end generated -->\nAfter.\n"
    (tmp_path / "docs" / "performance.md").write_text(page)
    text = generate.performance_page(tmp_path)
    assert text.startswith(f"Written by hand.\n{marker}\n| mesh |")
    assert text.endswith("|\n\n<!-- end generated -->\nAfter.\n") and "old" not in text


def test_the_generator_imports_neither_torch_nor_diffusers_nor_blender():
    code = (
        "import runpy, sys; runpy.run_path('docs/generate.py'); "
        "print(sorted({'bpy', 'diffusers', 'torch'} & set(sys.modules)))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


# --- The README and the links ----------------------------------------------------------------------
def test_the_readme_is_at_most_300_lines_and_opens_with_the_two_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 300
    assert readme.startswith("# 4-Doodle for Blender\n\n```bash\n")
    commands = [line for line in readme.split("```")[1].splitlines() if line.startswith("bash ")]
    ci_command = (ROOT / ".ci" / "run").read_text(encoding="utf-8").strip().splitlines()[-1]
    assert len(commands) == 2 and all(command.startswith("bash .ci/setup.sh && ") for command in commands)
    assert "--prompt" in commands[0] and commands[1] == ci_command, "CI runs the README's test command"


def anchors(page: Path) -> set[str]:
    """The heading anchors GitHub gives a page: lower case, punctuation dropped, spaces as dashes,
    a repeated heading numbered."""
    found: set[str] = set()
    for line in FENCE.sub("", page.read_text(encoding="utf-8")).splitlines():
        heading = re.match(r"#{1,6} (.*)", line)
        if heading:
            slug = re.sub(r"[^\w\- ]", "", heading[1].strip().lower()).replace(" ", "-")
            number = sum(1 for a in found if a == slug or re.fullmatch(re.escape(slug) + r"-\d+", a))
            found.add(f"{slug}-{number}" if number else slug)
    return found


def relative_links() -> list[tuple[Path, str]]:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    return [
        (page, target)
        for page in pages
        for target in LINK.findall(FENCE.sub("", page.read_text(encoding="utf-8")))
        if not re.match(r"[a-z]+:", target)
    ]


@pytest.mark.parametrize(
    "page, target", relative_links(), ids=lambda value: value.name if isinstance(value, Path) else value
)
def test_every_relative_link_leads_to_a_file_and_heading_that_exist(page: Path, target: str):
    path, _, fragment = target.partition("#")
    linked = (page.parent / path).resolve() if path else page
    assert linked.exists(), f"{page.name}: {target} leads to no file"
    if fragment:
        assert fragment in anchors(linked), f"{page.name}: {target} leads to no heading"
