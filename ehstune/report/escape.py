"""Escaping of user strings (a study's ``description``) for the HTML and Markdown reports.

The report blocks are HTML fragments that :mod:`ehstune.report.render` also turns into
Markdown. A user string goes into a block only through :func:`user_html`: whitespace runs
(newlines included) collapse to one space, so no heading, list or table can start; the text is
HTML-escaped and wrapped in a ``<span class="user">`` marker. :func:`user_markdown` converts
those spans for the Markdown twin: every character with an inline meaning is backslash-escaped
(CommonMark), so neither Markdown syntax nor raw HTML survives.
"""

from __future__ import annotations

import html
import re

_SPAN = re.compile(r'<span class="user">([^<]*)</span>')
#: Characters with an inline meaning in CommonMark or GitHub Markdown (``#``, ``-``, ``+``
#: and ``.`` matter only at the start of a line, which a one-line inline string never is).
_PUNCT = re.compile(r"([\\`*_\[\]<>&!|~$])")


def user_html(text: str) -> str:
    """``text`` as inline HTML: one line, escaped, marked as a user string."""
    return f'<span class="user">{html.escape(" ".join(text.split()))}</span>'


def markdown_escape(text: str) -> str:
    """``text`` as inline Markdown that renders literally (one line, punctuation escaped)."""
    return _PUNCT.sub(r"\\\1", " ".join(text.split()))


def user_markdown(fragment: str) -> str:
    """Replace each :func:`user_html` span of an HTML ``fragment`` by its Markdown escape,
    HTML-escaped again so that the fragment's final ``html.unescape`` restores it exactly."""
    return _SPAN.sub(
        lambda m: html.escape(markdown_escape(html.unescape(m.group(1))), quote=False), fragment
    )
