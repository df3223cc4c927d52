"""The documentation keeps up with the code: the command-line reference is the parser's, the
safety page's reaction table is the supervisor's, every image of a page exists, and the README
stays a few screens long with both set-up commands."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from usoctl.safety.supervisor import REACTIONS, Fault

ROOT = Path(__file__).resolve().parent.parent


def _hooks():
    spec = importlib.util.spec_from_file_location("mkdocs_hooks", ROOT / "mkdocs_hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cli_reference_page_is_the_parser():
    page = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    assert page == _hooks().cli_reference(), (
        "docs/reference/cli.md differs from the parser: run `python mkdocs_hooks.py`"
    )


def test_the_cli_reference_lists_every_subcommand_and_option():
    from usoctl.cli import build_parser

    page = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    hooks = _hooks()
    for name, _, sub in hooks._subparsers(build_parser()):
        assert f"## `usoctl {name}`" in page
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}" in page, (name, flag)


def test_a_changed_parser_makes_the_page_stale(monkeypatch):
    """The check can fail: a new option is missing from the committed page."""
    import usoctl.cli.replay as replay

    register = replay.register

    def register_with_one_more(subparsers):
        register(subparsers)
        subparsers.choices["replay"].add_argument("--new-option", help="not in the page")

    monkeypatch.setattr(replay, "register", register_with_one_more)
    page = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    generated = _hooks().cli_reference()
    assert "--new-option" in generated
    assert page != generated


def test_the_safety_page_gives_every_fault_its_reaction():
    page = (ROOT / "docs" / "concepts" / "safety.md").read_text(encoding="utf-8")
    rows = {}
    for line in page.splitlines():
        match = re.match(r"^\| `([a-z_]+)` \|[^|]*\| ([^|]*)\|", line)
        if match:
            rows[match.group(1)] = match.group(2).strip()
    assert set(rows) == {fault.value for fault in Fault}
    for fault, reaction in REACTIONS.items():
        assert rows[fault.value].split()[0].rstrip(",").lower() == reaction.name.lower(), fault


def test_the_readme_is_a_few_screens_with_both_set_up_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 250
    assert "python3 -m venv .venv && . .venv/bin/activate && pip install . && usoctl run" in readme
    assert (
        'python3 -m venv .venv && . .venv/bin/activate && pip install ".[test]" && pytest -q -n 2'
        in readme
    )


@pytest.mark.parametrize("page", sorted((ROOT / "docs").rglob("*.md")), ids=lambda p: p.name)
def test_every_image_of_the_docs_exists(page):
    for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", page.read_text(encoding="utf-8")):
        assert (page.parent / target).resolve().is_file(), (page.name, target)


def test_every_link_of_the_readme_into_the_repository_exists():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    local = [t for t in targets if not re.match(r"[a-z]+://", t)]
    assert local, "the README links into the docs"
    for target in local:
        assert (ROOT / target).is_file(), target
