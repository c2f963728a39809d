"""The VM stage of tools/test runs `pytest -m socketcan tests/socketcan`: a socketcan-marked test
anywhere else would be deselected on the host and never collected in the VM, so it must not exist."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def _marks_socketcan(tree: ast.Module) -> list[str]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr == "socketcan":
            base = node.value
            if isinstance(base, ast.Attribute) and base.attr == "mark":
                found.append(f"line {node.lineno}")
    return found


def test_every_socketcan_test_is_in_the_vm_stage_directory():
    stray = {}
    for path in TESTS.rglob("*.py"):
        if TESTS / "socketcan" in path.parents or path == Path(__file__):
            continue
        marks = _marks_socketcan(ast.parse(path.read_text(), str(path)))
        if marks:
            stray[str(path.relative_to(TESTS))] = marks
    assert stray == {}, f"socketcan tests outside tests/socketcan (never run by tools/test): {stray}"


def test_the_vm_stage_runs_that_directory():
    text = (TESTS.parent / "tools" / "test").read_text()
    assert "-m socketcan tests/socketcan" in text


def test_the_detector_sees_both_spellings():
    tree = ast.parse("import pytest\npytestmark = pytest.mark.socketcan\n"
                     "@pytest.mark.socketcan\ndef t(): pass\n")
    assert len(_marks_socketcan(tree)) == 2
