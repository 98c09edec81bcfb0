"""``hil commission --fix FILE``: a corrected rig file or scenario, where the fix is unambiguous.

Unambiguous are: two transducers swapped (their node IDs exchanged in the rig file, or
their roles where the two devices differ), an encoder counting backwards (its 0x6004
scale negated), an encoder scale off by a power of two (the scale divided by it), the
angle's latency (the scenario's ``[sensors.encoder] latency_s``) and the spool's
dynamics (``[spool]`` and ``[arc.valve]``: f_n, zeta, the delay). An offset (a
transducer, or a load that is not the file's?) and a scale that is not a power of two
(the encoder, or the valve's flow gain?) are not fixed: the report says what to measure.

The files are edited as text, line by line, so their comments stay; the result is loaded
again (the rig file by :func:`~hil.can.canopen.rig.load_rig`, the scenario by
:func:`~controller.params.load_scenario`) before it is kept. A rig file written elsewhere
gets its EDS paths rewritten relative to its new place.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.errors import ConfigError
from controller.params import Scenario, load_scenario
from hil.can.canopen.rig import load_rig
from hil.commissioning.checks import Check


@dataclass(frozen=True)
class Fix:
    """One correction: to the rig file (``rig_edits``) or to the scenario (``scenario_keys``)."""

    check: str
    description: str
    rig_edits: tuple[tuple[str, str, Any], ...] = ()
    """(node name, what, value): ``node_id`` or ``role_name`` set, ``scale_0x6004`` multiplied."""
    scenario_keys: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Table (``spool``, ``sensors.encoder``, ...) -> key -> value."""


def propose_fixes(checks: list[Check], scenario: Scenario, rig_path: Path | None) -> list[Fix]:
    """The unambiguous fixes for the problems in ``checks`` (see the module docstring)."""
    by = {c.name: c for c in checks}
    fixes: list[Fix] = []
    rig = load_rig(rig_path) if rig_path is not None else None
    ch = by.get("channels")
    if rig is not None and ch is not None and not ch.ok and "carries" in ch.values:
        carries = {k: v for k, v in ch.values["carries"].items() if k != v}
        if carries and sorted(carries) == sorted(carries.values()):
            edits = []
            nodes = {role: rig.node(role) for role in carries}
            if all(nodes.values()):
                same = len({(n.eds, n.product_code, n.device_type) for n in nodes.values()}) == 1
                for role, carried in carries.items():
                    node, other = nodes[role], nodes[carried]
                    if same:        # identical devices: the roles keep their blocks, the IDs move
                        edits.append((node.name, "node_id", other.node_id))
                    else:           # different devices: each keeps its ID, the roles move
                        edits.append((node.name, "role_name", (carried, other.name)))
                fixes.append(Fix("channels", "swap the " + "/".join(sorted(carries)) +
                                 (" node IDs" if same else " roles (the devices differ)"), tuple(edits)))
    enc = rig.node("encoder") if rig is not None else None
    pol = by.get("polarity")
    if enc is not None and pol is not None and not pol.ok and pol.values.get("cause") == "encoder_reversed":
        fixes.append(Fix("polarity", "negate the encoder's 0x6004 scale", ((enc.name, "scale_0x6004", -1.0),)))
    sc = by.get("scale")
    if enc is not None and sc is not None and not sc.ok and sc.values.get("power_of_two") is not None:
        n = sc.values["power_of_two"]
        fixes.append(Fix("scale", f"divide the encoder's 0x6004 scale by 2^{n}",
                         ((enc.name, "scale_0x6004", 2.0 ** -n),)))
    lat = by.get("latency")
    if lat is not None and not lat.ok and lat.values.get("q_late_problem"):
        value = round(max(0.0, scenario.sensors.encoder.latency_s + lat.values["q_late_s"]), 4)
        fixes.append(Fix("latency", f"the encoder's latency {value:g} s in the scenario",
                         scenario_keys={"sensors.encoder": {"latency_s": value}}))
    sp = by.get("spool")
    if sp is not None and not sp.ok and not sp.skipped:
        v = sp.values
        keys = {"natural_frequency_hz": round(v["f_n_hz"], 1), "damping_ratio": round(v["zeta"], 2),
                "transport_delay_periods": int(round(v["delay_periods"]))}
        tables = {"spool": dict(keys)}
        if scenario.arc.valve.model != "static":
            tables["arc.valve"] = dict(keys)
        fixes.append(Fix("spool", "the spool's fitted dynamics in the scenario", scenario_keys=tables))
    return fixes


def write_fix(fixes: list[Fix], path: Path, *, rig_path: Path | None, scenario_path: Path | None) -> list[Path]:
    """Write the corrected rig file to ``path`` (if a fix is to the rig file) and the corrected
    scenario (if one is to the scenario) to ``path`` too where there is no rig fix, else
    beside it as ``<stem>-scenario.toml``; returns the files written (none: nothing to fix).

    Raises:
        ConfigError: the file cannot be edited as planned, or the result does not load.
    """
    path = Path(path)
    written: list[Path] = []
    rig_fixes = [f for f in fixes if f.rig_edits]
    scenario_fixes = [f for f in fixes if f.scenario_keys]
    if rig_fixes:
        assert rig_path is not None
        text = Path(rig_path).read_text()
        blocks = {name: (start, end) for start, end, name in _blocks(text.split("\n"))}
        for fix in rig_fixes:          # edits keep the line count: the blocks stay where they were
            for node, what, value in fix.rig_edits:
                if node not in blocks:
                    raise ConfigError(f"{rig_path}: no [[node]] named {node!r} to edit")
                text = _edit_node(text, blocks[node], node, what, value, rig_path)
        text = _rebase_eds(text, Path(rig_path).parent, path.parent)
        _write_checked(path, text, load_rig)
        written.append(path)
    if scenario_fixes:
        target = path.with_name(path.stem + "-scenario.toml") if rig_fixes else path
        if scenario_path is not None:
            text = Path(scenario_path).read_text()
            for fix in scenario_fixes:
                for table, keys in fix.scenario_keys.items():
                    for key, value in keys.items():
                        text = _set_key(text, table, key, value)
            _write_checked(target, text, load_scenario)
        else:
            lines = ["# hil commission --fix: what the rig measured; merge these into the scenario"]
            for fix in scenario_fixes:
                for table, keys in fix.scenario_keys.items():
                    lines += ["", f"[{table}]"] + [f"{k} = {_toml(v)}" for k, v in keys.items()]
            _write(target, "\n".join(lines) + "\n")
        written.append(target)
    return written


def _write_checked(path: Path, text: str, loader) -> None:
    tmp = path.with_name(path.name + ".tmp")
    _write(tmp, text)
    try:
        loader(tmp)
    except Exception as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"hil commission --fix: the corrected {path.name} does not load: {exc}") from exc
    os.replace(tmp, path)


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise ConfigError(f"hil commission --fix: cannot write {path}: {exc.strerror or exc}") from exc


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    return '"' + str(value) + '"'


def _blocks(lines: list[str]) -> list[tuple[int, int, str]]:
    """(first line, end line, name) of every ``[[node]]`` block (its sub-tables included)."""
    starts = [i for i, line in enumerate(lines) if line.strip() == "[[node]]"]
    blocks = []
    for k, start in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else len(lines)
        for j in range(start + 1, end):            # a top-level table after the nodes ends it
            s = lines[j].strip()
            if s.startswith("[") and not s.startswith("[[node.") and not s.startswith("[node."):
                end = j
                break
        name = next((m.group(1) for line in lines[start:end]
                     if (m := re.match(r'\s*name\s*=\s*"([^"]*)"', line))), "")
        blocks.append((start, end, name))
    return blocks


def _edit_node(text: str, block: tuple[int, int], node: str, what: str, value: Any, rig_path: Path) -> str:
    lines = text.split("\n")
    start, end = block
    if what == "node_id":
        patterns = [(r"^(\s*node_id\s*=\s*)([^#\s]+)(.*)$", lambda m: f"{m.group(1)}{value}{m.group(3)}")]
    elif what == "role_name":
        role, name = value
        patterns = [(r'^(\s*role\s*=\s*)"[^"]*"(.*)$', lambda m: f'{m.group(1)}"{role}"{m.group(2)}'),
                    (r'^(\s*name\s*=\s*)"[^"]*"(.*)$', lambda m: f'{m.group(1)}"{name}"{m.group(2)}')]
    elif what == "scale_0x6004":
        def times(m: re.Match) -> str:
            return f"{m.group(1)}{float(m.group(2)) * value!r}"
        for i in range(start, end):
            if re.search(r"index\s*=\s*0x6004\b", lines[i]):
                new, n = re.subn(r"(scale\s*=\s*)([-+0-9.eE]+)", times, lines[i], count=1)
                if n:
                    lines[i] = new
                    return "\n".join(lines)
        raise ConfigError(f"{rig_path}: node {node!r} has no 0x6004 mapping with a scale to edit")
    else:
        raise ValueError(what)
    for pattern, repl in patterns:
        for i in range(start, end):
            new, n = re.subn(pattern, repl, lines[i], count=1)
            if n:
                lines[i] = new
                break
        else:
            raise ConfigError(f"{rig_path}: node {node!r} has no line matching {pattern!r} to edit")
    return "\n".join(lines)


def _rebase_eds(text: str, old_dir: Path, new_dir: Path) -> str:
    """Relative ``eds = "..."`` paths re-expressed from ``new_dir`` (the file's new place)."""
    if old_dir.resolve() == new_dir.resolve():
        return text

    def repl(m: re.Match) -> str:
        eds = Path(m.group(2))
        if eds.is_absolute():
            return m.group(0)
        target = (old_dir / eds).resolve()
        return f'{m.group(1)}"{os.path.relpath(target, new_dir.resolve())}"'
    return re.sub(r'^(\s*eds\s*=\s*)"([^"]*)"', repl, text, flags=re.MULTILINE)


def _set_key(text: str, table: str, key: str, value: Any) -> str:
    """``key = value`` in ``[table]`` of a TOML text: the line replaced (its comment kept), or
    added after the header; the table added at the end if there is none."""
    lines = text.split("\n")
    header = next((i for i, line in enumerate(lines) if re.match(rf"^\s*\[{re.escape(table)}\]\s*(#.*)?$", line)),
                  None)
    if header is None:
        return text.rstrip("\n") + f"\n\n[{table}]\n{key} = {_toml(value)}\n"
    end = next((j for j in range(header + 1, len(lines)) if lines[j].lstrip().startswith("[")), len(lines))
    for i in range(header + 1, end):
        m = re.match(rf"^(\s*{re.escape(key)}\s*=\s*)([^#]*?)(\s*#.*)?$", lines[i])
        if m:
            lines[i] = f"{m.group(1)}{_toml(value)}" + (f"  {m.group(3).strip()}" if m.group(3) else "")
            return "\n".join(lines)
    lines.insert(header + 1, f"{key} = {_toml(value)}")
    return "\n".join(lines)
