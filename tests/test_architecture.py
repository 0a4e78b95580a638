"""The package's layout: imports flow one way, no module imports another's private names, one exception hierarchy.

Layers, lowest first (a module may import from its own sub-package or a lower layer):
errors → jit/yamlio → config/metrics/paths/hysteresis → control, plant (siblings: neither imports the other) → runtime, fakedaq →
daemon → tools, bluesky (the optional Bluesky devices) → cli.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

import piezo_rt
from piezo_rt import errors

ROOT = Path(piezo_rt.__file__).resolve().parent
LAYER = {"errors": -2, "jit": -1, "yamlio": -1, "config_sections": -1, "config": 0, "metrics": 0, "paths": 0, "libc": 0, "hysteresis": 0, "lti": 0, "control": 1, "plant": 1, "runtime": 2, "fakedaq": 2,
         "daemon": 3, "tools": 4, "bluesky": 4, "cli": 5}


def _modules():
    for p in sorted(ROOT.rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = ["piezo_rt", *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), p


def _imports(name, path):
    """(target module, imported names, line) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target, [a.name for a in node.names], node.lineno


def _unit(module):
    """The layer key of a piezo_rt module: its sub-package, or the top-level module's name."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _all_edges():
    modules = {n for n, _ in _modules()}
    for name, path in _modules():
        for target, names, line in _imports(name, path):
            if not (target == "piezo_rt" or target.startswith("piezo_rt.")):
                continue
            subs = [n for n in names if f"{target}.{n}" in modules]   # "from . import observer": the submodule
            for n in subs:
                yield name, f"{target}.{n}", [], line, path
            rest = [n for n in names if n not in subs]
            if rest or not names:
                yield name, target, rest, line, path


def test_imports_flow_one_way():
    bad = []
    for src, dst, _, line, path in _all_edges():
        us, ud = _unit(src), _unit(dst)
        if us is None or ud is None or us == ud:
            continue
        if LAYER[ud] > LAYER[us] or (LAYER[ud] == LAYER[us]):
            bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {src} imports {dst}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_no_private_name_crosses_modules():
    bad = []
    for src, dst, names, line, path in _all_edges():
        for n in names:
            if n.startswith("_") and dst != src:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {src} imports {n} from {dst}")
        if dst.rsplit(".", 1)[-1].startswith("_") and dst.rsplit(".", 1)[-1] != "__main__":
            bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {src} imports the private module {dst}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle_between_modules():
    graph = {}
    for src, dst, _, _, _ in _all_edges():
        graph.setdefault(src, set()).add(dst)
    state = {}

    def visit(n, stack):
        state[n] = 1
        for m in graph.get(n, ()):
            if m not in graph or m == n:
                continue
            if state.get(m) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(m):] + [m]))
            if m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in list(graph):
        if n not in state:
            visit(n, [n])


def test_every_exception_class_is_a_piezo_rt_error():
    """One hierarchy: every exception class defined in the package derives from PiezoRtError."""
    found = []
    for mod in pkgutil.walk_packages(piezo_rt.__path__, "piezo_rt."):
        if mod.name.endswith("__main__"):
            continue
        m = importlib.import_module(mod.name)
        for _, obj in inspect.getmembers(m, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__ == m.__name__:
                found.append(obj)
                assert issubclass(obj, errors.PiezoRtError), f"{m.__name__}.{obj.__name__}"
                assert obj.exit_code in (errors.EXIT_USAGE, errors.EXIT_DAQ, errors.EXIT_TRIP, errors.EXIT_ERROR,
                                     errors.EXIT_GOAL)
    assert len(found) >= 8


def test_every_exception_class_is_defined_in_errors():
    """One home for the hierarchy: no module but piezo_rt.errors defines an exception class."""
    elsewhere = []
    for mod in pkgutil.walk_packages(piezo_rt.__path__, "piezo_rt."):
        if mod.name.endswith("__main__") or mod.name == "piezo_rt.errors":
            continue
        m = importlib.import_module(mod.name)
        elsewhere += [f"{m.__name__}.{obj.__name__}" for _, obj in inspect.getmembers(m, inspect.isclass)
                      if issubclass(obj, BaseException) and obj.__module__ == m.__name__]
    assert elsewhere == []


def test_no_module_over_900_lines():
    """One topic per module: none of the package's modules is longer than 900 lines."""
    root = Path(piezo_rt.__file__).parent
    long = {str(p.relative_to(root)): n for p in root.rglob("*.py")
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 900}
    assert long == {}
