"""The README and the pages in docs/ stay walkable: every relative link lands on a file, every
``#anchor`` on a heading, and the README keeps CI's test command.

No network and no Sphinx: links are parsed from the Markdown and anchors computed as
myst-parser computes them (``myst_heading_anchors``, GitHub's rule), so the same links work
on the repository and in the built site. ``.ci/run`` builds the site with warnings as
errors, which checks the cross-references Sphinx resolves (the toctree, the generated
command line page).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"

#: ``[text](target)`` and ``![alt](target)``; the target without spaces or a title.
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^(`{3,}|~{3,})")
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")
EXTERNAL = ("http://", "https://", "mailto:")
#: Pages whose headings are generated when the site is built (docs/_ext/cli_reference.py).
GENERATED = {DOCS / "reference" / "cli.md"}


def outside_fences(text: str) -> list[str]:
    """The lines of ``text`` outside fenced code blocks."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line.lstrip())
        if m:
            if fence is None:
                fence = m.group(1)[0] * len(m.group(1))
            elif m.group(1).startswith(fence):
                fence = None
            continue
        if fence is None:
            out.append(line)
    return out


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks, with inline code spans blanked out."""
    return [CODE_SPAN.sub("``", line) for line in outside_fences(text)]


def slug(title: str) -> str:
    """A heading's anchor, as myst-parser's default slug function makes it (GitHub's)."""
    title = re.sub(r"`([^`]*)`", r"\1", title)               # code spans keep their text
    title = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", title)   # links keep theirs
    return re.sub(r"[^\w\u4e00-\u9fff\- ]", "", title.strip().lower().replace(" ", "-"))


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file's headings (levels 1-4, myst_heading_anchors = 4)."""
    found = set()
    for line in outside_fences(path.read_text()):
        h = re.match(r"(#{1,4}) (.+?)\s*#*\s*$", line)
        if h:
            found.add(slug(h.group(2)))
    return found


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """One line per relative link of `page` whose file or heading is not there."""
    problems = []
    for n, line in enumerate(prose_lines(page.read_text()), 1):
        for target in LINK.findall(line):
            if target.startswith(EXTERNAL):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            where = f"{page.relative_to(root)}: [..]({target})"
            shown = dest.relative_to(root) if dest.is_relative_to(root) else dest
            if not dest.exists():
                problems.append(f"{where}: no file {shown}")
            elif anchor and dest.suffix == ".md" and dest not in GENERATED and anchor not in anchors(dest):
                problems.append(f"{where}: no heading with the anchor #{anchor} in {shown}")
    return problems


def test_the_readmes_links_and_anchors_resolve():
    assert broken_links(README) == []


@pytest.mark.parametrize("page", sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts),
                         ids=lambda p: str(p.relative_to(DOCS)))
def test_a_pages_links_and_anchors_resolve(page):
    assert broken_links(page) == []


def test_the_readme_is_a_landing_page_with_cis_test_command():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    command = ci[-1]
    assert command == ("python3 -m venv .venv && .venv/bin/pip install -e '.[test]' "
                       "&& .venv/bin/python -m pytest")
    assert command in text
    assert 'pytest -m "not slow"' in text


def test_the_link_checker_finds_a_broken_link_and_anchor(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "other.md").write_text("# Other\n\n## A `code` heading: here\n")
    page.write_text("[ok](other.md#a-code-heading-here) [gone](missing.md) [no](other.md#nope)\n"
                    "`[in code](missing.md)`\n```\n[in a fence](missing.md)\n```\n")
    problems = broken_links(page, root=tmp_path)
    assert len(problems) == 2
    assert "no file missing.md" in problems[0]
    assert "#nope" in problems[1]
