"""The map stays true: every package imports only what its ``__init__`` docstring allows.

Each package of the project (``controller``, ``hil`` and its subpackages,
``plant_emulator``, ``tools``) states its rules in its docstring:

* ``Imports allowed:`` the project's modules and packages it may import besides its own
  modules (an entry allows that module and everything inside it; ``(none)``: nothing);
  a subpackage counts as another package and must be listed. Indented lines continue it.
* ``Imports forbidden:`` modules it must not import, by top-level name (third-party
  libraries such as ``rerun``, or ``time`` for the pure controller) or project prefix.
* ``Sibling imports: no`` where its modules must not import each other (``hil.commands``:
  no command imports another).

The checker reads every module with :mod:`ast` (imports inside functions and ``if
TYPE_CHECKING:`` blocks count; so does ``importlib.import_module("literal")``) and
reports each import a rule refuses. It is tested on a broken copy of the tree, so a test
that cannot fail would show.
"""

from __future__ import annotations

import ast
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The project's top-level packages: imports of these are checked against "Imports allowed".
PROJECT = ("controller", "hil", "plant_emulator", "tools")


@dataclass(frozen=True)
class Rules:
    """What the modules of one package may import."""

    package: str
    allowed: tuple[str, ...]
    forbidden: tuple[str, ...]
    siblings: bool


def _rule_line(doc: str, key: str) -> str | None:
    """The value of ``key: ...`` in ``doc``, with its indented continuation lines."""
    match = re.search(rf"^{key}:[ \t]*(.*(?:\n[ \t]+\S.*)*)", doc, re.MULTILINE)
    return " ".join(match.group(1).split()) if match else None


def _names(value: str | None) -> tuple[str, ...]:
    if not value or value.startswith("(none)"):
        return ()
    return tuple(n.strip() for n in value.split(",") if n.strip())


def package_rules(root: Path) -> dict[str, Rules]:
    """The rules of every package under ``root``, by dotted name.

    Raises:
        AssertionError: a package's docstring lacks its ``Imports allowed`` or
            ``Imports forbidden`` line.
    """
    rules = {}
    for top in PROJECT:
        for init in sorted((root / top).rglob("__init__.py")):
            package = ".".join(init.parent.relative_to(root).parts)
            doc = ast.get_docstring(ast.parse(init.read_text())) or ""
            allowed, forbidden = _rule_line(doc, "Imports allowed"), _rule_line(doc, "Imports forbidden")
            assert allowed is not None and forbidden is not None, (
                f"{init.relative_to(root)}: its docstring must say 'Imports allowed: ...' and "
                f"'Imports forbidden: ...'")
            siblings = (_rule_line(doc, "Sibling imports") or "yes").lower() != "no"
            rules[package] = Rules(package, _names(allowed), _names(forbidden), siblings)
    return rules


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _exists(root: Path, dotted: str) -> bool:
    base = root.joinpath(*dotted.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def imports_of(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``path``; ``from X import y`` names ``X.y``
    where that is a module of the tree, else ``X``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(root, path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            for alias in node.names:
                candidate = f"{module}.{alias.name}"
                found.append((node.lineno, candidate if _exists(root, candidate) else module))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return found


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def violations(root: Path) -> list[str]:
    """Every import a package's rules refuse, as ``path:line: module imports X (why)``."""
    rules = package_rules(root)
    out = []
    for top in PROJECT:
        for path in sorted((root / top).rglob("*.py")):
            here = module_name(root, path)
            package = here if path.name == "__init__.py" else here.rpartition(".")[0]
            rule = rules[package]
            for line, imported in imports_of(root, path):
                where = f"{path.relative_to(root)}:{line}: {here} imports {imported}"
                forbidden = next((f for f in rule.forbidden if _within(imported, f)), None)
                if forbidden is not None:
                    out.append(f"{where} ({rule.package} forbids {forbidden})")
                    continue
                if imported.split(".")[0] not in PROJECT:
                    continue
                imported_package = imported if imported in rules else imported.rpartition(".")[0]
                if imported_package == package:
                    if not rule.siblings and imported != package and path.name != "__init__.py":
                        out.append(f"{where} ({rule.package}: its modules import each other: no)")
                    continue
                if not any(_within(imported, allowed) for allowed in rule.allowed):
                    out.append(f"{where} (not in {rule.package}'s 'Imports allowed')")
    return out


# ------------------------------------------------------------------------------ the project


def test_every_package_states_its_rules_and_names_only_real_modules():
    rules = package_rules(REPO)
    assert {"controller", "hil", "hil.can", "hil.can.native", "hil.loops", "hil.telemetry",
            "hil.study", "hil.node", "hil.benchmarks", "hil.commands", "plant_emulator",
            "plant_emulator.node", "tools"} <= set(rules)
    for rule in rules.values():
        for allowed in rule.allowed:
            assert _exists(REPO, allowed), f"{rule.package}: 'Imports allowed' names {allowed}, which is not a module"


def test_the_project_keeps_its_import_rules():
    assert violations(REPO) == []


def test_the_rules_say_what_the_issue_asks():
    rules = package_rules(REPO)
    # controller imports nothing of hil or plant_emulator, and no clock or bus
    assert rules["controller"].allowed == ()
    assert {"hil", "plant_emulator", "time", "can"} <= set(rules["controller"].forbidden)
    # hil.can knows no controller law; telemetry knows no bus; loops know neither bus nor Rerun
    for package in ("hil.can", "hil.can.native"):
        assert not any(_within(a, law) for a in rules[package].allowed
                       for law in ("controller.arc", "controller.pid", "controller.registry"))
    assert {"can", "cantools"} <= set(rules["hil.telemetry"].forbidden)
    assert not any(a.startswith("hil.can") for a in rules["hil.telemetry"].allowed)
    assert {"can", "cantools", "rerun"} <= set(rules["hil.loops"].forbidden)
    # no command imports another; the plant model imports nothing of hil
    assert not rules["hil.commands"].siblings
    assert not any(a.startswith("hil") for a in rules["plant_emulator"].allowed)


# ------------------------------------------------------------------------------ the checker


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of the project's packages to break on purpose."""
    for top in PROJECT:
        shutil.copytree(REPO / top, tmp_path / top, ignore=shutil.ignore_patterns("__pycache__"))
    assert violations(tmp_path) == []
    return tmp_path


@pytest.mark.parametrize("path, line, expected", [
    ("controller/arc.py", "from hil.loops.link import SensorSample", "controller forbids hil"),
    ("controller/model.py", "import time", "controller forbids time"),
    ("hil/loops/realtime.py", "import rerun", "hil.loops forbids rerun"),
    ("hil/loops/realtime.py", "from hil.can.native import protocol", "not in hil.loops's"),
    ("hil/telemetry/entities.py", "import can", "hil.telemetry forbids can"),
    ("hil/telemetry/client.py", "from hil.can.busconfig import open_bus", "not in hil.telemetry's"),
    ("hil/can/native/links.py", "from controller.arc import AdaptiveRobustController", "not in hil.can.native's"),
    ("hil/can/hub.py", "from hil.can.native.protocol import database", "not in hil.can's"),
    ("hil/commands/demo.py", "from hil.commands.run import run", "import each other: no"),
    ("hil/commands/run.py", "from . import demo", "import each other: no"),
    ("plant_emulator/plant.py", "from hil.errors import TransportError", "not in plant_emulator's"),
    ("hil/study/runs.py", "def _late():\n    import importlib\n    importlib.import_module('hil.node.run')",
     "not in hil.study's"),
])
def test_a_broken_rule_is_reported(tree: Path, path: str, line: str, expected: str):
    target = tree / path
    target.write_text(target.read_text() + "\n\n" + line + "\n")
    found = violations(tree)
    assert len(found) == 1 and found[0].startswith(path) and expected in found[0], found


def test_a_package_without_rules_is_refused(tree: Path):
    init = tree / "hil" / "loops" / "__init__.py"
    init.write_text('"""The loops."""\n')
    with pytest.raises(AssertionError, match="Imports allowed"):
        violations(tree)


@pytest.mark.parametrize("module", ["hil.commands.run", "hil.commands.demo", "hil.commands.soak",
                                    "hil.node.run", "plant_emulator.node.cli", "hil.can.hub_server"])
def test_a_run_without_telemetry_does_not_load_rerun(module: str):
    """Rerun is imported where a recording or a blueprint is made, not at a node's start: it was
    0.8 of the 1.4 s a `hil run` took to import here, and about a minute of each process's start
    in the vcan tier's VM."""
    import subprocess
    import sys

    code = f"import sys, {module}; print(sorted(m for m in sys.modules if m.split('.')[0] == 'rerun'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
