"""Sphinx configuration of the arcbf-hil documentation (Markdown through myst-parser).

Build: ``.venv/bin/sphinx-build -W --keep-going -n -b html docs docs/_build/html``
(``pip install -e '.[docs]'`` first). The command line reference is generated from
``hil.cli.build_parser()`` and ``plant_emulator.node.cli.build_parser()`` at build time (``docs/_ext/cli_reference.py``).
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))          # the packages, also without an editable install
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

project = "arcbf-hil"
author = "arcbf-hil contributors"
copyright = "2026, arcbf-hil contributors"

extensions = [
    "myst_parser",
    "cli_reference",                   # docs/_ext: the command line from the parsers
]

source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

# Anchors for headings down to level 4, GitHub-style, so that `page.md#a-heading` links work
# both on GitHub and here, and a broken one is a warning (an error under -W).
myst_heading_anchors = 4
myst_enable_extensions = []

html_theme = "alabaster"
html_title = "arcbf-hil"
html_static_path: list[str] = []
