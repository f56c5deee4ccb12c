"""The README and docs/ name only commands and flags that exist: every `cooplift COMMAND ... --flag` they show (in a
code span or a code block) is checked against that command's --help, and every relative link finds its file."""

from __future__ import annotations

import argparse
import re

from cooplift.app.cli import _parser
from tests.conftest import ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _helps() -> dict[str, str]:
    parser = _parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    return {name: p.format_help() for name, p in commands.items()}


def _snippets(text: str) -> list[str]:
    """Code blocks line by line, then inline code spans (a table cell's escaped | is an alternative, not a pipe)."""
    blocks = re.findall(r"^```[a-z]*\n(.*?)^```", text, flags=re.M | re.S)
    prose = re.sub(r"^```[a-z]*\n.*?^```", "", text, flags=re.M | re.S)
    return [line for b in blocks for line in b.splitlines()] + re.findall(r"`([^`\n]+)`", prose)


def _commands(snippet: str) -> list[tuple[str, list[str]]]:
    """(command, the flags after it) for each `cooplift COMMAND` in a snippet (up to the next one, or a comment)."""
    snippet = snippet.split(" #")[0]
    found = []
    for part in re.split(r"(?=\bcooplift (?:[a-z]+)\b)", snippet)[1:]:
        command = part.split()[1]
        found.append((command, re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", part)))
    return found


def test_every_command_and_flag_the_docs_name_is_in_its_help():
    helps = _helps()
    named, missing = 0, []
    for path in DOCS:
        for snippet in _snippets(path.read_text()):
            for command, flags in _commands(snippet):
                named += 1
                if command not in helps:
                    missing.append(f"{path.name}: `cooplift {command}` is no command ({snippet})")
                    continue
                missing += [f"{path.name}: `cooplift {command}` has no {f} ({snippet})" for f in flags
                            if not re.search(rf"(?<![\w-]){re.escape(f)}\b", helps[command])]
    assert named > 40 and not missing, "\n".join(missing)  # (the docs do name commands: the check is not empty)


def test_every_relative_link_of_the_docs_finds_its_file():
    broken = []
    for path in DOCS:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
            if "://" not in target and not (path.parent / target).exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_the_readme_fits_a_screen_or_two_and_every_doc_is_linked_from_it():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    assert [p.name for p in DOCS[1:] if f"](docs/{p.name})" not in readme] == []
