"""Edit an overlay TOML file in place of a few keys, keeping its other keys and comments.

tomllib can read TOML but not write it, and a rewrite from a dict would drop the user's comments, so
accepted parameters are written by replacing the value on the key's own line (or adding the line).
`set_keys` checks its result by parsing it and falls back to a plain dump when the file uses a
layout the line editor does not handle (dotted keys, inline tables): correct first, pretty second.
"""
from __future__ import annotations

import re
import tomllib
from typing import Any, Mapping

_HEADER = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _comment_start(line: str, start: int) -> int:
    """Index of an inline comment's '#' at or after `start`, outside strings; -1 if none."""
    quote = ""
    for i in range(start, len(line)):
        c = line[i]
        if quote:
            if c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c == "#":
            return i
    return -1


def _set_line(lines: list[str], table: str, key: str, value: str) -> None:
    key_re = re.compile(r"^(\s*)" + re.escape(key) + r"\s*=")
    start = end = None
    for i, line in enumerate(lines):
        m = _HEADER.match(line)
        if m:
            if start is not None:
                end = i
                break
            if m.group(1).strip() == table:
                start = i
    if start is None:
        if lines and lines[-1].strip():
            lines.append("\n")
        lines.extend([f"[{table}]\n", f"{key} = {value}\n"])
        return
    end = len(lines) if end is None else end
    for i in range(start + 1, end):
        m = key_re.match(lines[i])
        if m:
            line = lines[i].rstrip("\n")
            cut = _comment_start(line, m.end())
            head = f"{m.group(1)}{key} = {value}"
            if cut >= 0:
                # keep the comment in its column when the new value fits before it
                head = head.ljust(cut - 1) + " " + line[cut:]
            lines[i] = head + "\n"
            return
    last = start
    for i in range(start + 1, end):
        if lines[i].strip() and not lines[i].lstrip().startswith("#"):
            last = i
    lines.insert(last + 1, f"{key} = {value}\n")


def _dump(data: Mapping[str, Any]) -> str:
    out: list[str] = []

    def walk(prefix: str, table: Mapping[str, Any]) -> None:
        leaves = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if leaves:
            out.append(f"[{prefix}]")
            out.extend(f"{k} = {toml_value(v)}" for k, v in leaves.items())
            out.append("")
        for k, v in table.items():
            if isinstance(v, dict):
                walk(f"{prefix}.{k}" if prefix else k, v)

    walk("", data)
    return "\n".join(out)


def _get(data: Mapping[str, Any], dotted: str) -> Any:
    node: Any = data
    for part in dotted.split("."):
        node = node[part]
    return node


def set_keys(text: str, changes: Mapping[str, Any]) -> str:
    """`text` with each dotted key (`loop.speed_m_s`) set to its value; other lines kept."""
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    for dotted, value in changes.items():
        table, _, key = dotted.rpartition(".")
        _set_line(lines, table, key, toml_value(value))
    new = "".join(lines)
    want = {k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()}
    try:
        parsed = tomllib.loads(new)
        if all(_get(parsed, k) == v for k, v in want.items()):
            return new
    except (tomllib.TOMLDecodeError, KeyError, TypeError):
        pass
    data = tomllib.loads(text) if text.strip() else {}
    for dotted, value in want.items():
        node = data
        *parents, key = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[key] = value
    return "# written by the live tuning (ground station or console); comments could not be kept\n" + _dump(data)

