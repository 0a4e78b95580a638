"""Replace values in a YAML config's text, keeping its comments and layout (``piezo-rt tune --out``).

Handles block mappings (``key: value  # comment`` lines, nested by
indentation) with lists in flow style, as the presets write them, or in block
style (``- item`` lines, as ``yaml.safe_dump`` writes them: a replaced list
is written in flow style). A key the text lacks is added at the end of its
section (the section at the end of the file when it lacks that too). The
result is parsed back (by plain YAML 1.1, as any other tool would) and checked to hold the values
asked for. Values are written by :func:`piezo_rt.yamlio.scalar`, the project's one YAML writer.
"""

from __future__ import annotations

import re

import yaml

from .. import yamlio
from ..errors import ConfigError

_LINE = re.compile(r"^(?P<indent> *)(?P<key>[A-Za-z_][A-Za-z0-9_]*):(?P<rest>.*)$")
_ITEM = re.compile(r"^(?P<indent> *)- ")


def _block_sequence(lines, i, indent):
    """Index past the ``- item`` lines of a block sequence that starts after line ``i`` (``i + 1`` if none)."""
    j = i + 1
    while j < len(lines) and (not lines[j].strip() or lines[j].lstrip().startswith("#")):
        j += 1
    m = _ITEM.match(lines[j]) if j < len(lines) else None
    if not m or len(m["indent"]) < indent:
        return i + 1
    item_indent = len(m["indent"])
    end = j
    while j < len(lines):
        line = lines[j]
        if line.strip() and not line.lstrip().startswith("#"):
            lead = len(line) - len(line.lstrip(" "))
            if not (lead > item_indent or (lead == item_indent and _ITEM.match(line))):
                break
            end = j + 1
        j += 1
    return end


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
    i = 0
    while i < len(lines):
        line = lines[i]
        m = _LINE.match(line)
        if not m:
            i += 1
            continue
        indent = len(m["indent"])
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path = ".".join([k for _, k in stack] + [m["key"]])
        for j in range(len(stack)):
            ends[".".join(k for _, k in stack[:j + 1])] = i
        value, comment = _split_comment(m["rest"])
        end = i + 1
        if value.strip() == "":
            end = _block_sequence(lines, i, indent)
            if end == i + 1:                       # a mapping opens here
                stack.append((indent, m["key"]))
                ends[path] = i
                i += 1
                continue
            for j in range(len(stack)):
                ends[".".join(k for _, k in stack[:j + 1])] = end - 1
        if path in todo:
            new = f"{m['indent']}{m['key']}: {yamlio.scalar(todo.pop(path))}"
            if comment:
                column = len(line) - len(comment)          # keep the comment where it was, if the value fits
                new = (new.ljust(column) if len(new) < column else new + "  ") + comment
            lines[i:end] = [new]
            for k, v in list(ends.items()):
                if v >= end:
                    ends[k] = v - (end - i - 1)
                elif v > i:
                    ends[k] = i
            end = i + 1
        i = end
    # keys the text lacks: at the end of their deepest existing section
    for key, value in sorted(todo.items()):
        parts = key.split(".")
        depth = len(parts) - 1
        while depth > 0 and ".".join(parts[:depth]) not in ends:
            depth -= 1
        block = [f"{'  ' * d}{parts[d]}:" for d in range(depth, len(parts) - 1)]
        block.append(f"{'  ' * (len(parts) - 1)}{parts[-1]}: {yamlio.scalar(value)}")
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
    out = "\n".join(lines) + "\n"
    _check(out, values)
    return out


def _check(text, values):
    """Raise :class:`ConfigError`, naming the key, unless ``text`` parses (as YAML 1.1) and holds every
    dotted value of ``values``."""
    try:
        data = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as exc:
        raise ConfigError(f"the edited config is not YAML ({' '.join(str(exc).split())[:200]}): "
                          "its layout is not one this editor handles") from None
    for key, want in values.items():
        node = data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"{key}: missing after the edit: the config's layout is not one this editor "
                                  "handles (block mappings, one key a line)")
            node = node[part]
        if isinstance(want, tuple):
            want = list(want)
        if node != want:
            raise ConfigError(f"{key}: reads back as {yamlio.short(node)} after the edit, not {yamlio.short(want)}: "
                              "the config's layout is not one this editor handles")
