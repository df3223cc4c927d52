"""MkDocs hooks of the usoctl site, and the generator of its command-line reference.

- The docstrings' Sphinx roles (:class:`~a.b.C`) rendered as plain code. The docstrings are
  shared with the source (Google style, Sphinx cross-reference roles); in the HTML a role
  arrives as ``:class:<code>~a.b.C</code>``: keep the code, drop the role, and for a ``~``
  target keep only the last name (Sphinx's convention).
- ``docs/reference/cli.md`` is generated from the ``usoctl`` argument parser
  (:func:`cli_reference`): ``python mkdocs_hooks.py`` writes it, and the build fails (as does
  ``tests/test_docs.py``) when the committed page differs from the parser.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

_ROLE = re.compile(r":(?:class|meth|func|attr|data|mod|exc|obj):<code>(~?)([^<]*)</code>")

#: The generated page, relative to the repository root.
CLI_PAGE = Path("docs") / "reference" / "cli.md"

_HEADER = """\
# Command-line reference

<!-- Generated from the usoctl argument parser by `python mkdocs_hooks.py`: do not edit.
     The docs build and tests/test_docs.py fail when this page and the parser differ. -->

Every subcommand of `usoctl` and every option, as `usoctl SUBCOMMAND --help` shows them.
Exit codes: 0 success, 1 the supervisor stopped the run (or a check refused), 3 a run that
completed out of a tolerance (`usoctl run`), 2 bad input or a refusal before the first command
(one line on stderr, never a traceback).
"""


def _name(match: re.Match[str]) -> str:
    tilde, target = match.group(1), match.group(2)
    return f"<code>{target.rsplit('.', 1)[-1] if tilde else target}</code>"


def on_page_content(html: str, **kwargs: Any) -> str:
    return _ROLE.sub(_name, html)


def on_pre_build(config: Any, **kwargs: Any) -> None:
    """Refuse to build a site whose command-line reference is not the parser's."""
    page = Path(config["docs_dir"]) / "reference" / "cli.md"
    if not page.is_file() or page.read_text(encoding="utf-8") != cli_reference():
        raise SystemExit(
            f"{page} differs from the usoctl parser: run `python mkdocs_hooks.py` and commit it"
        )


def _cell(text: str) -> str:
    """``text`` fit for a Markdown table cell (one line, pipes escaped)."""
    return " ".join(text.split()).replace("|", "\\|")


def _help(action: argparse.Action, prog: str) -> str:
    """An action's help with argparse's ``%(default)s``-style fields filled in."""
    text = action.help or ""
    if "%" in text:
        fields = {**vars(action), "prog": prog}
        for key in ("choices",):
            if fields.get(key) is not None:
                fields[key] = ", ".join(map(str, fields[key]))
        try:
            text = text % fields
        except (KeyError, TypeError, ValueError):
            pass
    return text


def _flags(action: argparse.Action) -> str:
    """The option's spellings with its value's metavar, as the usage line writes them."""
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    if action.nargs == 0:
        return ", ".join(f"`{flag}`" for flag in action.option_strings)
    if action.metavar is not None:
        metavar = action.metavar if isinstance(action.metavar, str) else " ".join(action.metavar)
    elif action.choices is not None:
        metavar = "{" + ",".join(map(str, action.choices)) + "}"
    else:
        metavar = action.dest.upper()
    if action.nargs == "?":
        metavar = f"[{metavar}]"
    elif action.nargs in ("+", "*"):
        metavar = f"{metavar} [{metavar} ...]" if action.nargs == "+" else f"[{metavar} ...]"
    elif isinstance(action.nargs, int) and action.nargs > 1:
        metavar = " ".join([metavar] * action.nargs)
    return ", ".join(f"`{flag} {metavar}`" for flag in action.option_strings)


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS) or action.required:
        return ""
    if isinstance(action.default, (list, tuple)):
        return f"`{' '.join(map(str, action.default))}`"
    return f"`{action.default}`"


def _subparsers(parser: argparse.ArgumentParser) -> list[tuple[str, str, Any]]:
    """``(name, help, subparser)`` of a parser's subcommands, in help order."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
            for name, sub in action.choices.items():
                out.append((name, helps.get(name, ""), sub))
    return out


def _section(name: str, help_text: str, parser: argparse.ArgumentParser, level: int) -> list[str]:
    lines = [f"{'#' * level} `{name}`", ""]
    description = parser.description or help_text
    if description:
        lines += [" ".join(description.split()).replace("<", "&lt;"), ""]
    usage = parser.format_usage().strip().removeprefix("usage: ")
    lines += ["```text", " ".join(usage.split()), "```", ""]
    rows = [
        action
        for action in parser._actions
        if action.help != argparse.SUPPRESS
        and not isinstance(action, (argparse._HelpAction, argparse._SubParsersAction))
    ]
    if rows:
        lines += ["| argument | default | meaning |", "|---|---|---|"]
        for action in rows:
            required = " (required)" if action.required and action.option_strings else ""
            meaning = _cell(_help(action, parser.prog)).replace("<", "&lt;") + required
            lines.append(f"| {_cell(_flags(action))} | {_cell(_default(action))} | {meaning} |")
        lines.append("")
    for sub_name, sub_help, sub in _subparsers(parser):
        lines += _section(f"{name} {sub_name}", sub_help, sub, level + 1)
    return lines


def cli_reference() -> str:
    """The Markdown of ``docs/reference/cli.md``: every subcommand of ``usoctl`` (in help
    order, nested ones under their parent) with its usage and a table of its arguments."""
    from usoctl.cli import build_parser

    parser = build_parser()
    lines = [_HEADER]
    subs = _subparsers(parser)
    lines += [f"- [`usoctl {name}`](#usoctl-{name}): {_cell(text)}" for name, text, _ in subs]
    lines.append("")
    for name, text, sub in subs:
        lines += _section(f"usoctl {name}", text, sub, 2)
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    root = Path(__file__).resolve().parent
    sys.path.insert(0, str(root))
    (root / CLI_PAGE).parent.mkdir(parents=True, exist_ok=True)
    (root / CLI_PAGE).write_text(cli_reference(), encoding="utf-8")
    print(f"wrote {CLI_PAGE}")
