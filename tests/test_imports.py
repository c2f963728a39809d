"""The package's import graph: no module of rtcontrol.core imports itself back through others
(every import counts, function-level ones too), and the names moved between modules resolve."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "rtcontrol"


def _graph(folder: Path, prefix: str) -> dict[str, set[str]]:
    g: dict[str, set[str]] = {}
    for p in folder.glob("*.py"):
        name = f"{prefix}.{p.stem}"
        deps: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                deps.add(node.module)
                deps.update(f"{node.module}.{a.name}" for a in node.names)   # from pkg import mod
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        g[name] = {d for d in deps if d.startswith(prefix + ".")}
    return g


def _cycle(g: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(g.get(n, ())):
            if d not in g:
                continue
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(g):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_core_imports_form_no_circle() -> None:
    g = _graph(PKG / "core", "rtcontrol.core")
    assert "rtcontrol.core.kinematics" in g["rtcontrol.core.robot_config"]
    assert _cycle(g) is None, " -> ".join(_cycle(g) or [])


def test_cycle_finder_finds_a_circle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_command_and_flag_live_beside_state_and_reason() -> None:
    from rtcontrol.runtime import events, tick

    assert events.Command.START == 2 and events.Flag.STALL == 32
    assert tick.Command is events.Command and tick.Flag is events.Flag    # what the tick uses
