"""MkDocs hook: the docstrings' Sphinx roles (:class:`~a.b.C`) rendered as plain code.

The docstrings are shared with the source (Google style, Sphinx cross-reference roles); in the
HTML a role arrives as ``:class:<code>~a.b.C</code>``: keep the code, drop the role, and for
a ``~`` target keep only the last name (Sphinx's convention).
"""

from __future__ import annotations

import re
from typing import Any

_ROLE = re.compile(r":(?:class|meth|func|attr|data|mod|exc|obj):<code>(~?)([^<]*)</code>")


def _name(match: re.Match[str]) -> str:
    tilde, target = match.group(1), match.group(2)
    return f"<code>{target.rsplit('.', 1)[-1] if tilde else target}</code>"


def on_page_content(html: str, **kwargs: Any) -> str:
    return _ROLE.sub(_name, html)
