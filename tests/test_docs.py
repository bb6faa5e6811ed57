"""The repository's docs stand alone: nothing cites documents a clone does not have, and every
``docs/<name>.md`` (and every § section of it) that a file cites exists."""

from __future__ import annotations

import re
import shutil
import subprocess
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

#: Reference notes that lived beside the repository (never in a clone) and the folder they were in.
#: Built from parts so that this file does not cite them itself.
_OUTSIDE_NAMES = ("METHODS", "HTMAP", "VISER", "DATASETS", "STYLE", "TRAINING", "LAYOUT")
OUTSIDE = re.compile(r"\b(" + "|".join(_OUTSIDE_NAMES) + r")(\.md\b| §)|shared" + "/docs")
#: ``docs/<name>.md``, optionally followed by § sections: "docs/methods.md §3", "… §1.4–§1.9, §2".
CITATION = re.compile(r"\bdocs/([A-Za-z0-9_\-]+)\.md`?((?:(?:[ ,;/–-]|and|or)*§\d+(?:\.\d+)*(?: B\d+(?:/B\d+)*)?)*)")
SECTION = re.compile(r"§(\d+(?:\.\d+)*)")
#: A repository file named by its path, e.g. ``odoviz_server/curation/sampling.py`` (renamed modules).
REPO_PATH = re.compile(r"(?<![\w/.])((?:odoviz_server|parsers|plugins|tests|benchmarks|web)/[\w/]+\.(?:py|js|html|css))\b")
#: Relative markdown links between the docs, e.g. ``[datasets](datasets.md)``.
DOC_LINK = re.compile(r"\]\(([A-Za-z0-9_\-]+\.md)(?:#[^)]*)?\)")
SKIP_DIRS = {".git", ".mypy_cache", ".ruff_cache", ".pytest_cache", "__pycache__", "node_modules", ".venv"}
TEXT_SUFFIXES = {".py", ".md", ".js", ".html", ".css", ".toml", ".cfg", ".txt", ".json", ".yml", ".yaml",
                 ".ini", ".sh", ".rst"}


@cache
def repo_files() -> tuple[Path, ...]:
    """Tracked (and not ignored untracked) files; a plain walk where git is not available."""
    if shutil.which("git") and (ROOT / ".git").exists():
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                             capture_output=True, check=True).stdout.decode()
        return tuple(ROOT / name for name in out.split("\0") if name)
    return tuple(p for p in ROOT.rglob("*") if p.is_file() and not SKIP_DIRS & set(p.relative_to(ROOT).parts))


@cache
def text_files() -> tuple[tuple[Path, str], ...]:
    """(path, text) of every repository text file (by suffix, or README/LICENSE-like names)."""
    found = []
    for path in repo_files():
        if path.suffix.lower() not in TEXT_SUFFIXES and path.suffix:
            continue
        if path.is_symlink() or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        try:
            found.append((path, data.decode("utf-8")))
        except UnicodeDecodeError:
            continue
    return tuple(found)


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def line_of(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def doc_sections(name: str) -> set[str]:
    """The § numbers of ``docs/<name>.md``'s headings ("## §1.4 The mapping loop" -> "1.4")."""
    text = (DOCS / f"{name}.md").read_text(encoding="utf-8")
    return {m.group(1) for line in text.splitlines() if line.startswith("#") for m in SECTION.finditer(line)}


def test_files_are_found() -> None:
    names = {rel(p) for p, _ in text_files()}
    assert "README.md" in names and "tests/test_docs.py" in names and "odoviz_server/app.py" in names


def test_nothing_cites_documents_outside_the_repository() -> None:
    hits = [f"{rel(p)}:{line_of(text, m.start())}: {m.group(0)!r}"
            for p, text in text_files() for m in OUTSIDE.finditer(text)]
    assert not hits, "cite the project's docs/ instead:\n" + "\n".join(hits)


def test_every_cited_doc_exists() -> None:
    missing = [f"{rel(p)}:{line_of(text, m.start())}: docs/{m.group(1)}.md"
               for p, text in text_files() for m in CITATION.finditer(text)
               if not (DOCS / f"{m.group(1)}.md").is_file()]
    assert not missing, "cited docs that do not exist:\n" + "\n".join(missing)


def test_every_cited_section_exists() -> None:
    wrong = []
    for p, text in text_files():
        for m in CITATION.finditer(text):
            name, sections = m.group(1), SECTION.findall(m.group(2))
            if sections and (DOCS / f"{name}.md").is_file():
                have = doc_sections(name)
                wrong += [f"{rel(p)}:{line_of(text, m.start())}: docs/{name}.md §{s}" for s in sections
                          if s not in have]
    assert not wrong, "cited sections without a heading of that number:\n" + "\n".join(wrong)


def test_cited_repository_files_exist() -> None:
    """A module named by its path in a doc, docstring or comment still exists (catches a move)."""
    stale = [f"{rel(p)}:{line_of(text, m.start())}: {m.group(1)}" for p, text in text_files()
             for m in REPO_PATH.finditer(text) if not (ROOT / m.group(1)).exists()]
    assert not stale, "paths of files that do not exist (moved or renamed?):\n" + "\n".join(stale)


def test_links_between_docs_resolve() -> None:
    broken = [f"{rel(p)}: {m.group(1)}" for p, text in text_files() if p.parent == DOCS and p.suffix == ".md"
              for m in DOC_LINK.finditer(text) if not (DOCS / m.group(1)).is_file()]
    assert not broken, "links to docs that do not exist:\n" + "\n".join(broken)


def test_readme_lists_every_doc() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    unlisted = sorted(p.name for p in DOCS.glob("*.md") if f"docs/{p.name}" not in readme)
    assert not unlisted, f"README.md's documentation list misses: {unlisted}"


@pytest.mark.parametrize("text, expected", [
    ("see " + "METHODS" + ".md §2", True),
    ("(" + "HTMAP" + " §4.2)", True),
    ("../../shared" + "/docs/" + "X.md", True),
    ("docs/methods.md §2", False),
    ("HTMAP_RESULTS = 1", False),
    ("README.md", False),
])
def test_outside_pattern(text: str, expected: bool) -> None:
    assert bool(OUTSIDE.search(text)) is expected


def test_citation_pattern_reads_sections() -> None:
    m = CITATION.search("(docs/htmap_reference.md §1.6, §1.9 B1/B8, §3) and docs/methods.md §3 (Eq. 3.1)")
    assert m is not None and m.group(1) == "htmap_reference"
    assert SECTION.findall(m.group(2)) == ["1.6", "1.9", "3"]
    quoted = CITATION.search("see `docs/datasets.md` §8")
    assert quoted is not None and SECTION.findall(quoted.group(2)) == ["8"]
    ranges = CITATION.search("docs/htmap_reference.md §1.4–§1.7: the mapper")
    assert ranges is not None and SECTION.findall(ranges.group(2)) == ["1.4", "1.7"]
