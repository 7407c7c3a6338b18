"""Text for viser's markdown elements that stays text.

viser renders a markdown element's content as HTML in every browser that shows it, raw HTML
included. Anything that did not come from this module's own literals (a run's name or label,
an error message quoting a value, an option a client sent) goes through :func:`plain` first:
the HTML-special characters become entities and every other ASCII punctuation character is
backslash-escaped, so that the text can open no tag, link, image, emphasis or code span and is
shown exactly as it was written.
"""

from __future__ import annotations

import re
import unicodedata

MAX_TEXT_CHARS = 300
"""Longest piece of outside text shown; the rest is cut and marked with an ellipsis."""

_HTML_ENTITIES = {"&": "&amp;", "<": "&lt;", ">": "&gt;"}
_MARKDOWN_PUNCTUATION = frozenset("\\`*_{}[]()#+-.!|~=:/$^%?@,;\"'")
_SPACES = re.compile(r"\s+")


def plain(text: object, *, max_chars: int = MAX_TEXT_CHARS) -> str:
    """``text`` as markdown that renders as exactly these characters, on one line.

    Control and format characters are dropped and whitespace runs become one space (a
    newline could start a block such as a heading or an HTML block).
    """
    s = "".join(
        ch
        for ch in str(text)
        if ch.isspace() or unicodedata.category(ch) not in ("Cc", "Cf", "Cs", "Co", "Cn")
    )
    s = _SPACES.sub(" ", s).strip()
    if len(s) > max_chars:
        s = s[: max_chars - 1] + "…"
    out = []
    for ch in s:
        if ch in _HTML_ENTITIES:
            out.append(_HTML_ENTITIES[ch])
        elif ch in _MARKDOWN_PUNCTUATION:
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out)
