"""The command line reference, generated from the argparse parsers at build time.

A page holding the line ``<!-- cli-reference: MODULE:FUNCTION -->`` gets, in its place, the
``--help`` of the parser that ``MODULE.FUNCTION()`` returns and of every subcommand below it
(one heading each, so ``cli.md#hil-run`` is a link), through Sphinx's ``source-read`` event:
the page is never edited by hand and cannot fall behind the code (it is read again on every
build, also an incremental one).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
from pathlib import Path

MARKER = re.compile(r"^<!-- cli-reference: ([\w.]+):(\w+) -->$", re.MULTILINE)
WIDTH = "100"       # argparse wraps to $COLUMNS: fixed, so a build does not depend on the terminal


def _subcommands(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    for action in parser._actions:                     # argparse has no public accessor
        if isinstance(action, argparse._SubParsersAction):
            seen: list[argparse.ArgumentParser] = []
            for sub in action.choices.values():        # aliases map to the same parser
                if all(sub is not s for s in seen):
                    seen.append(sub)
            return seen
    return []


def render(parser: argparse.ArgumentParser, level: int = 2) -> str:
    """Markdown: a heading with the parser's prog, its help, then each subcommand's, nested."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        text = parser.format_help().rstrip()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old
    out = [f"{'#' * level} `{parser.prog}`", "", "````text", text, "````", ""]
    for sub in _subcommands(parser):
        out.append(render(sub, min(level + 1, 4)))
    return "\n".join(out)


def _source_read(app, docname: str, source: list[str]) -> None:
    def replace(match: re.Match) -> str:
        module = importlib.import_module(match.group(1))
        return render(getattr(module, match.group(2))())
    source[0] = MARKER.sub(replace, source[0])


def _always_outdated(app, env, added, changed, removed) -> list[str]:
    """The pages with a marker are read again on every build: the parsers may have changed."""
    return [doc for doc in env.found_docs
            if MARKER.search(Path(env.doc2path(doc)).read_text(encoding="utf-8"))]


def setup(app):
    app.connect("source-read", _source_read)
    app.connect("env-get-outdated", _always_outdated)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
