"""Every reference the README, ``docs/`` and the product's own text make to the code resolves: a
module or a name in it (``doodle4d.core.files.parse_json``, ``core.config.settings``,
``bench.stage_speed``), a file or folder of the repository (``core/optim/stage2.py``,
``docs/batch.md``), the module of a ``python -m`` command and the script of ``python x.py`` and
``blender ... --python x.py`` (as diffusers' ``utils/check_repo.py`` checks its repository).

Read: README.md and docs/*.md (code blocks too); the comments and string literals (docstrings,
messages, usage lines) of core/, operators/, ui/, doodle4d_addon/, bench/, build.py and
docs/generate.py. Resolved without importing anything: a module is a file of the source tree under
the name the package gives it (pyproject's package-dir; ``core.x`` is short for
``doodle4d.core.x``), a name is one its module defines or imports at top level (or a submodule of a
package), a name after a class is one the class body defines; deeper names are not checked.

Not checked: references outside the repository (``../shared/...``), paths with a placeholder or a
glob (``OUT/<slug>/``, ``toy/*.json``), generated folders (``dist/``, ``out/``), the tests' own
text (they name stale things on purpose), flags and their values, ``blender -c doodle4d`` (the
command the extension registers) and modules of other projects (``python -m pip``)."""

from __future__ import annotations

import ast
import functools
import io
import re
import tokenize
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# pyproject's package-dir, and the short names the text uses for the package's folders.
PACKAGE_DIRS = {
    "doodle4d": "doodle4d_addon", "doodle4d.core": "core", "doodle4d.operators": "operators",
    "doodle4d.ui": "ui", "core": "core", "operators": "operators", "ui": "ui", "bench": "bench",
}  # fmt: skip
PAGES = ("README.md", "docs")
CODE = ("core", "operators", "ui", "doodle4d_addon", "bench", "build.py", "docs/generate.py")
# Dotted words that are names of something else, not modules: the sketch file's format.
NOT_MODULES = {"doodle4d.sketch"}
BL_IDNAME = re.compile(r'bl_idname = "(doodle4d\.\w+)"')
FLAG_BEFORE = re.compile(r"--[\w-]+[ =]$")  # a path given as a flag's value: what a run writes
PLACEHOLDER = re.compile(r"/(?:[A-Z_]+|[a-z])\.\w+$")  # bench/results/NAME.jsonl, a.jsonl

DOTTED = re.compile(r"(?<![\w./-])(?:doodle4d|core|operators|ui|bench)(?:\.[A-Za-z_]\w*)+")
PATH = re.compile(
    r"(?<![\w./-])(?:core|operators|ui|doodle4d_addon|bench|docs|tests|\.ci)/[\w./-]*(?![\w*<{])"
)
PYTHON_M = re.compile(r"(?<![-\w])python[\d.]*\s+(?:-\w+\s+)*-m\s+([\w.]+)")
PYTHON_SCRIPT = re.compile(r"(?<![-\w])python[\d.]*\s+(?:-\w+\s+)*([\w./-]+\.py)\b")
BLENDER_PYTHON = re.compile(r"\bblender\b[^\n`\"']*?\s--python\s+([\w./-]+)")
OURS = ("doodle4d", "core", "operators", "ui", "bench")
FILE_SUFFIXES = (".py", ".md", ".toml", ".json", ".jsonl", ".sh")


@dataclass(frozen=True)
class Reference:
    file: Path
    line: int
    kind: str  # "name", "path", "python -m", "python script", "blender --python"
    text: str

    def __str__(self) -> str:
        where = self.file.relative_to(ROOT) if self.file.is_relative_to(ROOT) else self.file
        return f"{where}:{self.line}: {self.kind} {self.text!r}"


# --- Finding references ----------------------------------------------------------------------------
def references_in_text(text: str, file: Path, first_line: int = 1) -> list[Reference]:
    found = []
    for kind, pattern in (("python -m", PYTHON_M), ("python script", PYTHON_SCRIPT),
                          ("blender --python", BLENDER_PYTHON)):  # fmt: skip
        for match in pattern.finditer(text):
            found.append(Reference(file, first_line + text.count("\n", 0, match.start(1)), kind, match[1]))
    commands = {(ref.line, ref.text) for ref in found}
    for kind, pattern in (("name", DOTTED), ("path", PATH)):
        for match in pattern.finditer(text):
            word, line = match[0].rstrip("."), first_line + text.count("\n", 0, match.start())
            if (line, word) in commands:
                continue  # the module or script of a command: checked as the command
            if kind == "path" and (FLAG_BEFORE.search(text, 0, match.start()) or PLACEHOLDER.search(word)):
                continue
            found.append(Reference(file, line, kind, word))
    return found


def references_in_python(path: Path) -> list[Reference]:
    """The references in the comments and string literals of a Python file."""
    found = []
    for token in tokenize.generate_tokens(io.StringIO(path.read_text(encoding="utf-8")).readline):
        if token.type in (tokenize.COMMENT, tokenize.STRING):
            found += references_in_text(token.string, path, token.start[0])
    return found


def scanned_files(root: Path = ROOT) -> list[Path]:
    files = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    for place in CODE:
        files += [root / place] if place.endswith(".py") else sorted((root / place).rglob("*.py"))
    return [f for f in files if "__pycache__" not in f.parts]


def references(files: list[Path]) -> list[Reference]:
    found = []
    for file in files:
        if file.suffix == ".py":
            found += references_in_python(file)
        else:
            found += references_in_text(file.read_text(encoding="utf-8"), file)
    return found


# --- Resolving them --------------------------------------------------------------------------------
@functools.cache
def defined_names(path: Path) -> dict[str, ast.AST]:
    """What a module defines or imports at top level (inside top-level ``if``/``try`` too)."""
    names: dict[str, ast.AST] = {}
    tree = ast.parse(path.read_text(encoding="utf-8"))
    body = list(tree.body)
    while body:
        node = body.pop(0)
        if isinstance(node, (ast.If, ast.Try)):
            body += [*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", [])]
            body += [n for handler in getattr(node, "handlers", []) for n in handler.body]
        for name in _bound(node):
            names[name] = node
    return names


def _bound(node: ast.AST) -> list[str]:
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return [node.name]
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return [(alias.asname or alias.name).split(".")[0] for alias in node.names]
    targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
    if isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
        return [n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)]
    return []


def class_names(node: ast.ClassDef) -> set[str]:
    return {name for child in node.body for name in _bound(child)}


def module_file(dotted: str, root: Path = ROOT) -> tuple[Path | None, list[str]]:
    """The file of the longest module prefix of ``dotted`` and the names after it."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        prefix, rest = ".".join(parts[:cut]), parts[cut:]
        base = next((p for p in sorted(PACKAGE_DIRS, key=len, reverse=True)
                     if prefix == p or prefix.startswith(p + ".")), None)  # fmt: skip
        if base is None:
            continue
        folder = (
            root / PACKAGE_DIRS[base] / Path(*prefix[len(base) + 1 :].split(".") if prefix != base else ())
        )
        for candidate in (folder / "__init__.py", folder.with_suffix(".py")):
            if candidate.is_file():
                return candidate, rest
        if folder.is_dir() and base == "bench" and prefix == base:
            return folder, rest  # bench/: a folder of scripts, no __init__.py
    return None, parts


def why_stale(ref: Reference, root: Path = ROOT) -> str | None:
    """Why ``ref`` leads nowhere, or None when it resolves."""
    if ref.kind == "name":
        return _why_name_stale(ref.text, root)
    if ref.kind == "python -m":
        if not ref.text.startswith(OURS):
            return None
        path, rest = module_file(ref.text, root)
        if path is None or rest:
            return "no such module"
        if path.name == "__init__.py" and not (path.parent / "__main__.py").is_file():
            return "a package without __main__.py"
        return None
    return None if (root / ref.text).exists() else "no such file or folder"


@functools.cache
def blender_names(root: Path) -> frozenset[str]:
    """``doodle4d.*`` words that name Blender things: the operators' ``bl_idname`` and the
    scene's ``doodle4d`` settings (a preset file's ``doodle4d.frames``), one per option."""
    from doodle4d.core.config.requests import OPTIONS  # standard library only

    files = [p for folder in ("operators", "ui", "doodle4d_addon") for p in (root / folder).rglob("*.py")]
    idnames = {m[1] for p in files for m in BL_IDNAME.finditer(p.read_text(encoding="utf-8"))}
    return frozenset(idnames | {f"doodle4d.{option.name}" for option in OPTIONS})


def _why_name_stale(dotted: str, root: Path) -> str | None:
    if dotted in NOT_MODULES or dotted.endswith(FILE_SUFFIXES) or dotted in blender_names(root):
        return None
    path, rest = module_file(dotted, root)
    if path is None:
        return "no such module"
    if not rest or path.is_dir():
        return None if path.is_file() or not rest else _bench_script(path, rest)
    names = defined_names(path)
    if rest[0] not in names:
        if path.name == "__init__.py" and (path.parent / rest[0]).is_dir():
            return None  # a sub-package named after something else of the same name
        return f"{path.relative_to(root)} defines no {rest[0]!r}"
    node = names[rest[0]]
    if len(rest) > 1 and isinstance(node, ast.ClassDef) and rest[1] not in class_names(node):
        return f"{rest[0]} ({path.relative_to(root)}) defines no {rest[1]!r}"
    return None


def _bench_script(folder: Path, rest: list[str]) -> str | None:
    return None if (folder / f"{rest[0]}.py").is_file() else f"no {rest[0]}.py in bench/"


@functools.cache
def modules(root: Path) -> tuple[str, ...]:
    """Every module of the package by its short name (``core.config.settings``, ``batch.cli``)."""
    names = []
    for folder, short in (("core", "core"), ("operators", "operators"), ("ui", "ui"), ("doodle4d_addon", "")):
        for path in sorted((root / folder).rglob("*.py")):
            parts = [p for p in path.relative_to(root / folder).with_suffix("").parts if p != "__init__"]
            names.append(".".join([short, *parts] if short else ["doodle4d", *parts]))
    return tuple(names)


def suggestion(ref: Reference, root: Path = ROOT) -> str:
    """Where a stale name's or file's module is now, when one module alone fits: `` (now X)``."""
    if ref.kind == "path" and ref.text.endswith(".py"):
        parts = ref.text.removesuffix(".py").split("/")
        fits = [m for m in modules(root) if m.split(".")[-1] == parts[-1] and m.startswith(parts[0] + ".")]
        if len(fits) != 1:
            return ""
        path, _ = module_file(fits[0], root)
        new = fits[0].replace(".", "/") + ("/" if path is not None and path.name == "__init__.py" else ".py")
        return f" (now {new})"
    if ref.kind != "name":
        return ""
    prefix = "doodle4d." if ref.text.startswith("doodle4d.") else ""
    parts = ref.text.removeprefix("doodle4d.").split(".")
    for k in range(1, len(parts)):
        head, tail = parts[k], parts[k + 1 :]
        ours = [m for m in modules(root) if m.startswith(parts[0] + ".")]
        named = [m for m in ours if m.split(".")[-1] == head]
        defining = [f"{m}.{head}" for m in ours if _defines(m, head, root)]
        for fits in (named, defining):
            fits = [m for m in fits if _why_name_stale(".".join([m, *tail]), root) is None]
            if len(fits) == 1:
                return f" (now {prefix}{'.'.join([fits[0], *tail])})"
    return ""


def _defines(module: str, name: str, root: Path) -> bool:
    """Whether ``module`` defines ``name`` itself (not by importing it)."""
    path, rest = module_file(module, root)
    if path is None or rest or not path.is_file() or name not in defined_names(path):
        return False
    return not isinstance(defined_names(path)[name], (ast.Import, ast.ImportFrom))


def stale(files: list[Path], root: Path = ROOT) -> list[str]:
    return [
        f"{ref} — {why}{suggestion(ref, root)}" for ref in references(files) if (why := why_stale(ref, root))
    ]


# --- The tests -------------------------------------------------------------------------------------
def test_every_reference_in_the_readme_docs_and_product_text_resolves():
    found = stale(scanned_files())
    assert not found, f"{len(found)} stale references:\n" + "\n".join(found)


def test_the_scan_reads_every_kind_of_reference():
    kinds = {ref.kind for ref in references(scanned_files())}
    assert kinds == {"name", "path", "python -m", "python script", "blender --python"}


def test_a_planted_stale_reference_of_each_kind_is_reported(tmp_path: Path):
    page = tmp_path / "page.md"
    page.write_text(
        "Run `python -m doodle4d.core.worker` and `blender -b --python doodle4d_addon/batch/__main__.py`.\n"
        "Stale: `core.settings.Stage1Settings`, `doodle4d.core.files.read_json`,\n"
        "`core/optim/stage3.py`, `python -m doodle4d.nope`, `blender -b --python doodle4d_addon/batch.py`,\n"
        "`python bench/missing.py`, `core.config.settings.Stage1Settings.no_such_field`.\n",
        encoding="utf-8",
    )
    code = tmp_path / "module.py"
    code.write_text('"""See :func:`core.estimate.RateTracker`."""\n# docs/nowhere.md\n', encoding="utf-8")
    found = stale([page, code])
    texts = [line.split(": ", 1)[1] for line in (f.replace(str(tmp_path) + "/", "") for f in found)]
    assert len(found) == 9, "\n".join(found)
    for planted in ("name 'core.settings.Stage1Settings'", "name 'doodle4d.core.files.read_json'",
                    "path 'core/optim/stage3.py'", "python -m 'doodle4d.nope'",
                    "blender --python 'doodle4d_addon/batch.py'", "python script 'bench/missing.py'",
                    "name 'core.config.settings.Stage1Settings.no_such_field'",
                    "name 'core.estimate.RateTracker'", "path 'docs/nowhere.md'"):  # fmt: skip
        assert any(text.startswith(planted) for text in texts), planted


def test_a_report_line_says_where_what_and_why(tmp_path: Path):
    page = tmp_path / "page.md"
    page.write_text(
        "line one\nsee `core.files.read_json` and `core.settings.Stage1Settings`\n", encoding="utf-8"
    )
    first, second = stale([page])
    assert first.endswith(":2: name 'core.files.read_json' — core/files.py defines no 'read_json'")
    assert second.endswith(
        ":2: name 'core.settings.Stage1Settings' — core/__init__.py defines no 'settings'"
        " (now core.config.settings.Stage1Settings)"
    ), "a moved module's new place is named"


def test_what_resolves_is_not_reported(tmp_path: Path):
    page = tmp_path / "page.md"
    page.write_text(
        "`doodle4d.core.config.settings.Stage1Settings.iterations`, `core.files.parse_json`, "
        "`doodle4d.batch`, `python -m doodle4d.batch`, `python -m bench.raster`, `python -m pip`, "
        "`python build.py --validate`, `docs/batch.md`, `core/config/`, `bench.stage_speed`, "
        "`doodle4d.sketch`, `OUT/<slug>/`, `toy/*.json`, `out/a-teapot/`, `sketch.json`\n",
        encoding="utf-8",
    )
    assert stale([page]) == []
