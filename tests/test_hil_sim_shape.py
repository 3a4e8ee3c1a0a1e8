"""The simulator's shape (issue 20): no function in tests/hil_sim/ longer than 100 lines, except the
course parser, `course.parse_course`: one flat pass over the schema of docs/hil.md, each field's
check beside its one-line error; split up, the schema would be read in pieces."""
from __future__ import annotations

import ast
from pathlib import Path

SIM = Path(__file__).resolve().parent / "hil_sim"
LIMIT = 100
EXEMPT = {("course.py", "parse_course")}


def test_no_function_longer_than_the_limit():
    long = []
    for path in sorted(SIM.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > LIMIT and (path.name, node.name) not in EXEMPT:
                    long.append(f"{path.name}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
