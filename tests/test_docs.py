"""The docs stay true to the tree: every file README.md and the docs name exists, every command they name runs
(``--help``, exit 0), and the settings reference is the generated page.

What is read: README.md, bench/README.md and docs/*.md, outside HTML comments (those hold the places kept for pages
still to come). Named files are the targets of relative Markdown links (resolved from the page's folder) and, in
inline code and code blocks, the words that start with a top-level entry of the repository (``sim/``, ``docs/``,
``pyproject.toml``, ...; resolved from the root; a glob must match something; words with placeholders such as
``<card>`` are skipped). Commands are ``tissue-mppi SUBCOMMAND`` and ``python -m MODULE`` in inline code and code
blocks; their ``--help`` runs in one subprocess for all of them (each module run as ``__main__``, as ``python -m``
does).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from control import settings_doc

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", ROOT / "bench" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TOP = {p.name for p in ROOT.iterdir() if not p.name.startswith(".git")} - {"results", "build", "dist"}
TOP |= {".ci"}

_COMMENT = re.compile(r"<!--.*?-->", re.S)
_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
_INLINE = re.compile(r"`([^`\n]+)`")
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_PLACEHOLDER = re.compile(r"[<>{}$]|\bNAME\b|\bDIR\b|\bPATH\b|\bX\b|\.\.\.")


def page_text(page: Path) -> str:
    return _COMMENT.sub("", page.read_text())


def code_of(text: str) -> list[str]:
    """The code blocks' lines and the inline code spans of a page (HTML comments already removed)."""
    blocks = _FENCE.findall(text)
    rest = _FENCE.sub("", text)
    return [line for b in blocks for line in b.splitlines()] + _INLINE.findall(rest)


def named_paths(page: Path, text: str | None = None) -> list[tuple[str, Path]]:
    """(as written, resolved path) for every file or folder ``page`` names."""
    text = page_text(page) if text is None else text
    out = []
    for target in _LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        path = target.split("#")[0]
        out.append((target, (page.parent / path).resolve()))
    for code in code_of(text):
        for word in code.split():
            word = word.strip("'\",;:()[]").split("::")[0].rstrip(".")
            first = word.split("/")[0]
            if "/" not in word and word not in TOP:
                continue
            if first not in TOP or "=" in word or _PLACEHOLDER.search(word):
                continue
            out.append((word, ROOT / word))
    return out


def missing(pairs: list[tuple[str, Path]]) -> list[str]:
    """The names whose path does not exist (a glob: matches nothing)."""
    bad = []
    for written, path in pairs:
        if any(c in str(path) for c in "*?["):
            if not list(ROOT.glob(str(path.relative_to(ROOT)))):
                bad.append(written)
        elif not path.exists():
            bad.append(written)
    return bad


def named_commands(texts: list[str]) -> tuple[set[str], set[str]]:
    """(tissue-mppi subcommands, python -m modules) named in code; "" is the bare ``tissue-mppi``."""
    subs, modules = set(), set()
    for text in texts:
        for code in code_of(text):
            for m in re.finditer(r"(?:^|[\s;&|(])tissue-mppi(?:\s+([a-z][a-z-]*))?", code):
                subs.add(m.group(1) or "")
            for m in re.finditer(r"python3? -m ([A-Za-z_][\w.]*)", code):
                if not any(part.isupper() for part in m.group(1).split(".")):  # bench.NAME: a placeholder
                    modules.add(m.group(1))
    return subs, modules


# run in one fresh interpreter: each command's --help, its exit status as one JSON line
_HELP_RUNNER = r"""
import contextlib, io, json, runpy, sys
subs, modules = json.loads(sys.argv[1])
def status(call):
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            call()
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException as e:
        return f"{type(e).__name__}: {e}"
    return 0
from app.cli import main
for sub in subs:
    print(json.dumps(["tissue-mppi " + sub, status(lambda: main([sub, "--help"] if sub else ["--help"]))]), flush=True)
for mod in modules:
    def run(mod=mod):
        sys.argv = [mod, "--help"]
        runpy.run_module(mod, run_name="__main__", alter_sys=True)
    print(json.dumps(["python -m " + mod, status(run)]), flush=True)
"""


def test_every_named_file_exists():
    bad = {p.relative_to(ROOT).as_posix(): missing(named_paths(p)) for p in PAGES}
    bad = {page: names for page, names in bad.items() if names}
    assert not bad, f"files named in the docs that do not exist: {bad}"


def test_the_path_check_sees_a_missing_file():
    # the check itself: a page naming files that do not exist is caught, in a link and in code alike
    text = "See [the guide](no_such_page.md), run `python sim/no_such_module.py` or `docs/experiments/*.nope`.\n"
    pairs = named_paths(ROOT / "docs" / "index.md", text)
    assert sorted(missing(pairs)) == ["docs/experiments/*.nope", "no_such_page.md", "sim/no_such_module.py"]
    assert missing(named_paths(ROOT / "README.md", "`sim/solver.py`, [docs](docs/index.md#x)\n")) == []


def test_every_named_command_has_help():
    subs, modules = named_commands([page_text(p) for p in PAGES])
    assert "" in subs and "run" in subs and "bench.bench_mppi" in modules  # the README's own, found
    proc = subprocess.run([sys.executable, "-c", _HELP_RUNNER, json.dumps([sorted(subs), sorted(modules)])],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)  # fmt: skip
    results = dict(json.loads(line) for line in proc.stdout.splitlines() if line.startswith("["))
    expected = {f"tissue-mppi {s}" for s in subs} | {f"python -m {m}" for m in modules}
    assert set(results) == expected, f"the help runner stopped: {proc.stderr[-2000:]}"
    failed = {cmd: rc for cmd, rc in results.items() if rc != 0}
    assert not failed, f"commands named in the docs whose --help fails: {failed}"


@pytest.mark.parametrize("page", ["README.md", "docs/index.md"])
def test_index_and_readme_reach_every_docs_page(page):
    text = page_text(ROOT / page)
    linked = {target.resolve() for _, target in named_paths(ROOT / page, text)}
    pages = set((ROOT / "docs").glob("*.md")) - {ROOT / "docs" / "index.md"}
    if page == "README.md":
        pages = {ROOT / "docs" / "index.md"}
    assert not pages - linked, f"{page} does not link {sorted(p.name for p in pages - linked)}"


def test_the_settings_reference_is_the_generated_page():
    # docs/settings.md is rendered from the settings' descriptions; after adding or changing a setting, regenerate it
    assert settings_doc.PAGE.read_text() == settings_doc.render(), (
        f"docs/settings.md is not current: run `{settings_doc.REGENERATE}`"
    )
