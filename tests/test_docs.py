"""The documentation site: what the code cites exists, and the reference renders docstrings.

Code and comments cite the model as a docs page and heading, e.g.
``docs/model/controller.md, §Off-side pressure regulator``. These tests read every such
citation in the repository and check that the page exists and has that heading, so a renamed
heading or page breaks the suite rather than the reader. The site itself is built with
warnings as errors by ``scripts/test.sh``.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType

import pytest

from tests.conftest import REPO

DOCS = REPO / "docs"
SOURCES = ("progvalve", "server", "web", "tests", "benchmarks", "examples", "scripts")
SUFFIXES = {".py", ".js", ".html", ".css", ".md", ".sh", ".toml"}
CITATION = re.compile(r"\bdocs/([\w./-]+\.md)")
NEXT_HEADING = re.compile(r"^(?:,\s*|\s+and\s+)§")


def headings(page: Path) -> list[str]:
    """The headings of a Markdown page (outside code fences), longest first."""
    out, fenced = [], False
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith(("```", "~~~")):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6}\s+(.+?)\s*(?:\{[^}]*\})?\s*$", line)):
            out.append(m.group(1))
    return sorted(out, key=len, reverse=True)


def cited_files() -> list[Path]:
    files = [REPO / "README.md"]
    for top in SOURCES:
        for p in sorted((REPO / top).rglob("*")):
            skip = "vendor" in p.parts or "artifacts" in p.parts or p == Path(__file__)
            if p.suffix in SUFFIXES and not skip:  # this file's own cases are checked below
                files.append(p)
    return files


def bad_citations(text: str) -> list[str]:
    """Every citation in ``text`` whose page or heading does not exist, as ``page §heading``."""
    bad = []
    for m in CITATION.finditer(text):
        page = DOCS / m.group(1)
        if not page.is_file():
            bad.append(f"docs/{m.group(1)} (no such page)")
            continue
        rest = text[m.end() :].split("\n", 1)[0]
        known = headings(page)
        first = re.match(r",\s*§", rest)
        pos = first.end() if first else None
        while pos is not None:
            found = next(
                (
                    h
                    for h in known
                    if rest.startswith(h, pos) and not rest[pos + len(h) :][:1].isalnum()
                ),
                None,
            )
            if found is None:
                bad.append(f"docs/{m.group(1)} §{rest[pos : pos + 40]}")
                break
            pos += len(found)
            nxt = NEXT_HEADING.match(rest[pos:])
            pos = pos + nxt.end() if nxt else None
    return bad


def test_every_citation_names_an_existing_page_and_heading() -> None:
    problems = []
    for path in cited_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        problems += [f"{path.relative_to(REPO)}: {b}" for b in bad_citations(text)]
    assert not problems, "citations of pages or headings that do not exist:\n" + "\n".join(problems)


def test_the_citation_check_finds_what_is_missing() -> None:
    good = "cites (docs/model/controller.md, §Off-side pressure regulator and §DRC)."
    assert bad_citations(good) == []
    assert bad_citations("(docs/model/boom.md, §The reference boom)") == []
    assert bad_citations("see docs/model/nowhere.md") == ["docs/model/nowhere.md (no such page)"]
    wrong = bad_citations("(docs/model/controller.md, §Off-side regulator)")
    assert wrong == ["docs/model/controller.md §Off-side regulator)"]
    # a heading cited as the prefix of a longer word is not that heading
    assert bad_citations("(docs/model/controller.md, §DRCs)") != []


@pytest.fixture(scope="module")
def prose_ext() -> ModuleType:
    found = importlib.util.spec_from_file_location("griffe_prose", DOCS / "griffe_prose.py")
    assert found and found.loader
    mod = importlib.util.module_from_spec(found)
    found.loader.exec_module(mod)
    return mod


def test_reference_moves_prose_after_an_item_list_to_notes(prose_ext: ModuleType) -> None:
    doc = "Summary.\n\nAttributes\n----------\nx:\n    The x.\n\nThe arrays are copied.\n"
    out = prose_ext.move_prose_to_notes(doc)
    assert out.splitlines()[-3:] == ["Notes", "-----", "The arrays are copied."]
    items = "Parameters\n----------\na, b:\n    Two.\nc : float\n    Three.\n"
    assert prose_ext.move_prose_to_notes(items) == items.rstrip("\n")


def test_reference_renders_sphinx_roles_as_code(prose_ext: ModuleType) -> None:
    text = "See :class:`FlowMap`, :func:`~progvalve.batch.run_batch` and :mod:`progvalve.sim`."
    assert prose_ext.roles_to_code(text) == "See `FlowMap`, `run_batch` and `progvalve.sim`."
