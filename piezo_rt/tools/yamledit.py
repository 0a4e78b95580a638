"""Replace values in a YAML config's text, keeping its comments and layout (``piezo-rt tune --out``).

Handles the block-mapping style of the presets: ``key: value  # comment``
lines, nested by two-space indentation, lists in flow style. A key the text
lacks is added at the end of its section (the section at the end of the file
when it lacks that too).
"""

from __future__ import annotations

import re

import yaml

_LINE = re.compile(r"^(?P<indent> *)(?P<key>[A-Za-z_][A-Za-z0-9_]*):(?P<rest>.*)$")


def _scalar(value):
    """One YAML flow value: floats at full precision, lists in brackets."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    if isinstance(value, str):
        return yaml.safe_dump(value, default_style=None).strip().removesuffix("...").strip() if value else '""'
    return str(value)


def _split_comment(rest):
    """``(value, comment)`` of what follows ``key:`` (a ``#`` outside quotes starts the comment)."""
    quote = None
    for i, ch in enumerate(rest):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or rest[i - 1] in " \t"):
            return rest[:i], rest[i:]
    return rest, ""


def replace_values(text, values):
    """``text`` with the dotted keys of ``values`` set (``{"controller.eps": 1.0, ...}``).

    Returns
    -------
    str
    """
    lines = text.splitlines()
    todo = dict(values)
    stack = []                                   # (indent, key) of the open mappings
    ends = {}                                    # dotted section -> index of its last line
    for i, line in enumerate(lines):
        m = _LINE.match(line)
        if not m:
            continue
        indent = len(m["indent"])
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path = ".".join([k for _, k in stack] + [m["key"]])
        for j in range(len(stack)):
            ends[".".join(k for _, k in stack[:j + 1])] = i
        value, comment = _split_comment(m["rest"])
        if value.strip() == "":
            stack.append((indent, m["key"]))
            ends[path] = i
            continue
        if path in todo:
            new = f"{m['indent']}{m['key']}: {_scalar(todo.pop(path))}"
            if comment:
                column = len(line) - len(comment)          # keep the comment where it was, if the value fits
                new = (new.ljust(column) if len(new) < column else new + "  ") + comment
            lines[i] = new
    # keys the text lacks: at the end of their deepest existing section
    for key, value in sorted(todo.items()):
        parts = key.split(".")
        depth = len(parts) - 1
        while depth > 0 and ".".join(parts[:depth]) not in ends:
            depth -= 1
        block = [f"{'  ' * d}{parts[d]}:" for d in range(depth, len(parts) - 1)]
        block.append(f"{'  ' * (len(parts) - 1)}{parts[-1]}: {_scalar(value)}")
        if depth == 0:
            lines += [""] + block if not lines or lines[-1].strip() else block
            ends.update({".".join(parts[:d + 1]): len(lines) - len(block) + d for d in range(len(parts) - 1)})
        else:
            at = ends[".".join(parts[:depth])] + 1
            lines[at:at] = block
            for k, v in list(ends.items()):
                if v >= at:
                    ends[k] = v + len(block)
            for d in range(depth, len(parts) - 1):
                ends[".".join(parts[:d + 1])] = at + d - depth
            for d in range(depth):
                ends[".".join(parts[:d + 1])] = max(ends[".".join(parts[:d + 1])], at + len(block) - 1)
    return "\n".join(lines) + "\n"
