"""A griffe extension for the API reference: docstrings read as the numpy style means them.

* Some docstrings close a ``Parameters`` or ``Attributes`` list with a plain paragraph. The
  numpy parser reads each unindented line of it as one more item (a sentence for a name, an
  empty description), which renders badly or not at all. Such a paragraph goes under a
  ``Notes`` heading.
* Sphinx roles (``:class:`FlowMap```, ``:func:`~progvalve.batch.run_batch```) become inline
  code, as Markdown has no roles.

Docstrings are changed only in what the site renders, not on disk.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ITEM_SECTIONS = {"parameters", "attributes", "other parameters", "raises", "warns"}
_ROLE = re.compile(r":(?:py:)?(?:class|meth|func|mod|attr|data|exc|obj|const):`(~?)([^`]+)`")
_ITEM = re.compile(r"^\*{0,2}[A-Za-z_][\w.]*(\s*,\s*\*{0,2}[A-Za-z_][\w.]*)*\s*(:.*)?$")


def move_prose_to_notes(text: str) -> str:
    """``text`` with every unindented paragraph that ends an item list put under Notes."""
    lines = text.splitlines()
    out: list[str] = []
    section = ""
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() and nxt.strip() and set(nxt.strip()) == {"-"}:
            section = line.strip().lower()
            out += [line, nxt]
            i += 2
            continue
        prose = (
            section in _ITEM_SECTIONS
            and line.strip() != ""
            and not line.startswith((" ", "\t"))
            and not _ITEM.match(line.strip())
            and i > 0
            and lines[i - 1].strip() == ""
        )
        if prose:
            out += ["Notes", "-----"]
            section = "notes"
        out.append(line)
        i += 1
    return "\n".join(out)


def roles_to_code(text: str) -> str:
    """``:class:`~a.b.C``` → ```C```, ``:func:`a.f``` → ```a.f```."""
    return _ROLE.sub(
        lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text
    )


class ProseToNotes(griffe.Extension):
    """Apply :func:`move_prose_to_notes` and :func:`roles_to_code` to every docstring."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = roles_to_code(move_prose_to_notes(obj.docstring.value))
