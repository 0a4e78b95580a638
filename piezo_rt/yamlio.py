"""The project's YAML: the strict reader of config files and the one writer of YAML values.

Reading (:func:`read_text`, :func:`parse`, :func:`parse_value`): a regular file of at most
:data:`MAX_CONFIG_BYTES`, UTF-8, one document, no key given twice, ``1e7`` read as a float (YAML 1.2);
every failure is one :class:`~piezo_rt.errors.ConfigError` line naming the file and the line, never a
traceback (NUL and control characters, truncated or invalid YAML, nesting too deep, huge integers).

Writing (:func:`number`, :func:`scalar`, :func:`dump`): what any YAML loader, 1.1 or 1.2, reads back as
the same value: a float always with a decimal point (``1.0e-05``, not ``1e-05``, which YAML 1.1 reads
as a string), full precision (``repr``), strings quoted when they would read as something else.
``piezo-rt identify``, ``tune --out`` and ``check --show`` write through these.
"""

from __future__ import annotations

import json
import math
import os
import re
import reprlib
import stat

import yaml

from .errors import ConfigError

#: a config file larger than this is refused before it is read (the presets are about 8 kB)
MAX_CONFIG_BYTES = 1 << 20

_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict = 3, 8, 8, 4
_repr.maxstring, _repr.maxother, _repr.maxlong = 80, 80, 40


def short(v):
    """``repr(v)``, cut to a readable length: an error message is one line, whatever the file holds."""
    return _repr.repr(v)


# ------------------------------------------------------------------ reading
def read_text(path, errors="strict"):
    """The text of a config file, refused before reading if it is not a regular file of at most
    :data:`MAX_CONFIG_BYTES`; ``errors`` as for ``bytes.decode`` (``"strict"``: invalid UTF-8 is an error).

    Raises
    ------
    ConfigError
        Naming the file and what is wrong, in one line.
    """
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{path}: cannot read config: not a regular file")
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {st.st_size} bytes is too large for a config: at most "
                              f"{MAX_CONFIG_BYTES} bytes (1 MiB)")
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:               # it grew after the stat
        raise ConfigError(f"{path}: too large for a config: at most {MAX_CONFIG_BYTES} bytes (1 MiB)")
    try:
        return raw.decode("utf-8", errors=errors)
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(f"{path}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line {line} "
                          f"(offset {exc.start}): save the file as UTF-8") from None


#: the safe loader on libyaml's parser where PyYAML has it: a config in 6 ms instead of 60 ms (the daemon reads
#: its config on the way to READY); the constructor and the resolver below are Python's either way
_SafeLoader = yaml.CSafeLoader if getattr(yaml, "__with_libyaml__", False) else yaml.SafeLoader


class _Loader(_SafeLoader):
    """SafeLoader that reads ``1e7`` and ``1.0e-4`` as floats (YAML 1.2), not strings, and refuses a key
    given twice in one mapping (plain YAML keeps the last), naming its key path and lines.

    Merge keys (``<<: *base``) are allowed: the mapping's own keys override the merged ones.
    """

    def __init__(self, stream):
        super().__init__(stream)
        self.key_paths = {}           # id(node) -> key path, filled top-down as mappings are constructed

    def construct_sequence(self, node, deep=False):
        base = self.key_paths.get(id(node), "")
        for i, child in enumerate(getattr(node, "value", ())):
            self.key_paths.setdefault(id(child), f"{base}[{i}]")
        return super().construct_sequence(node, deep=deep)

    def construct_mapping(self, node, deep=False):
        base = self.key_paths.get(id(node), "")
        first_line = {}
        for key_node, value_node in getattr(node, "value", ()):
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                seen = first_line.get(key)
            except TypeError:         # unhashable: SafeLoader names it below
                continue
            path = f"{base}.{key}" if base else str(key)
            line = key_node.start_mark.line + 1
            if seen is not None:
                raise ConfigError(f"line {line}: duplicate key {short(path) if not path.isprintable() else path} "
                                  f"(first at line {seen}): a key may appear once")
            first_line[key] = line
            self.key_paths.setdefault(id(value_node), path)
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node):
        digits = sum(ch.isdigit() for ch in str(node.value))
        if digits > MAX_INT_DIGITS:
            path = self.key_paths.get(id(node), "a value")
            raise ConfigError(f"line {node.start_mark.line + 1}: {path}: an integer of {digits} digits is not "
                              f"allowed: at most {MAX_INT_DIGITS}")
        return super().construct_yaml_int(node)


#: an integer in a config has at most this many digits (Python refuses to convert more than 4300)
MAX_INT_DIGITS = 30
_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)

_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+][0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _problem(exc, text=""):
    """One line of a YAML error: where (line, column) and what, without PyYAML's source snippet."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        context = exc.context or ""
        if exc.context and exc.context_mark and exc.problem_mark and exc.context_mark.line != exc.problem_mark.line:
            context += f" (from line {exc.context_mark.line + 1})"
        return where + "; ".join(p for p in (context, exc.problem) if p)
    if isinstance(exc, yaml.reader.ReaderError) and isinstance(exc.character, int):
        line = text.count("\n", 0, exc.position) + 1
        column = exc.position - (text.rfind("\n", 0, exc.position) + 1) + 1
        return (f"line {line}, column {column}: unacceptable character #x{exc.character:04x}: "
                f"{exc.reason} (a config is text: no NUL or control characters)")
    return " ".join(str(exc).split())


def parse_value(text):
    """A value given on the command line (``KEY=VALUE``), read as YAML like the config file; else the text."""
    try:
        return yaml.load(text, Loader=_Loader)
    except (yaml.YAMLError, RecursionError):
        return text


def parse(text, name="config"):
    """The one YAML document of a config's text, parsed with the strict loader (no validation).

    Raises
    ------
    ConfigError
        Naming ``name`` and the line: invalid YAML (NUL or control characters included), a duplicate
        key, more than one document, an empty document (nothing but comments), or a document that is
        not a mapping of sections.
    """
    loader = None
    try:
        loader = _Loader(text)            # the reader checks the characters here: a NUL raises already
        node = loader.get_single_node()
        data = None if node is None else loader.construct_document(node)
    except yaml.composer.ComposerError as exc:
        if exc.problem == "but found another document":
            raise ConfigError(f"{name}: line {exc.problem_mark.line + 1}: a second YAML document ('---'): "
                              "a config is one document") from None
        raise ConfigError(f"{name}: invalid YAML: {_problem(exc, text)}") from None
    except yaml.YAMLError as exc:
        if "maximum nesting depth" in str(exc):         # libyaml's own bound (Python's parser: RecursionError)
            raise ConfigError(f"{name}: invalid config: nested too deeply to read ({_problem(exc, text)})") from None
        raise ConfigError(f"{name}: invalid YAML: {_problem(exc, text)}") from None
    except ConfigError as exc:
        raise ConfigError(f"{name}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{name}: invalid config: nested too deeply to read") from None
    finally:
        if loader is not None:
            loader.dispose()
    if data is None:
        raise ConfigError(f"{name}: empty config (no settings, only comments or nothing): "
                          "it must state at least daq.backend (sim or daqmx)")
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: the document is a {type(data).__name__} ({short(data)}), "
                          "not a mapping of sections (daq:, controller:, ...)")
    return data


# ------------------------------------------------------------------ nested mappings
def overlay(base, over):
    """``over`` merged into ``base``, deeply: a mapping is merged key by key, any other value (a number, a
    string, a list) replaces the base's; an empty section (``daq:`` and nothing) changes nothing."""
    out = dict(base)
    for key, value in over.items():
        below = out.get(key)
        if isinstance(below, dict) and (isinstance(value, dict) or value is None):
            out[key] = overlay(below, value or {})
        else:
            out[key] = value
    return out


def flatten(data, prefix=""):
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: the dotted keys of a nested mapping."""
    out = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


# ------------------------------------------------------------------ writing
def _kind(x):
    """``"b"``, ``"i"`` or ``"f"``: a Python or a NumPy bool, integer or other number."""
    if isinstance(x, bool):
        return "b"
    if isinstance(x, int):
        return "i"
    kind = getattr(getattr(x, "dtype", None), "kind", "f")
    return {"b": "b", "i": "i", "u": "i"}.get(kind, "f")


def number(x):
    """A number as YAML that every loader reads back exactly: ints as ints, floats by ``repr`` with a
    decimal point (``1e-05`` -> ``1.0e-05``, which YAML 1.1 would otherwise read as a string), and
    ``.inf``/``-.inf``/``.nan``; None as ``null``."""
    if x is None:
        return "null"
    kind = _kind(x)
    if kind == "b":
        return "true" if x else "false"
    if kind == "i":
        return str(int(x))
    x = float(x)
    if math.isnan(x):
        return ".nan"
    if math.isinf(x):
        return ".inf" if x > 0 else "-.inf"
    r = repr(x)
    if "e" in r and "." not in r.split("e")[0]:
        m, e = r.split("e")
        r = f"{m}.0e{e}"
    return r


def _string(s):
    """A string as a YAML scalar: plain when both YAML 1.1 and this reader read it back as that string."""
    if not s:
        return '""'
    plain = yaml.safe_dump(s, default_style=None, width=1 << 30).strip().removesuffix("...").strip()
    try:
        if "\n" not in plain and yaml.safe_load(plain) == s and yaml.load(plain, Loader=_Loader) == s:
            return plain
    except yaml.YAMLError:
        pass
    return json.dumps(s, ensure_ascii=False)       # a YAML double-quoted scalar


def scalar(value):
    """One YAML flow value: numbers by :func:`number`, lists (and tuples) in brackets, strings quoted when
    needed, ``None`` as ``null``."""
    if value is None:
        return "null"
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, (list, tuple)) or (hasattr(value, "tolist") and getattr(value, "ndim", 0) > 0):
        return "[" + ", ".join(scalar(v) for v in (value.tolist() if hasattr(value, "tolist") else value)) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_string(str(k))}: {scalar(v)}" for k, v in value.items()) + "}"
    return number(value)


def dump(data, indent=0):
    """A nested mapping as block-style YAML (mappings by indentation, lists in flow style), one key a line.

    Returns
    -------
    str
        Text that :func:`parse` (and plain ``yaml.safe_load``) reads back as ``data``.
    """
    lines = []
    pad = " " * indent
    for key, value in data.items():
        if isinstance(value, dict) and value:
            lines.append(f"{pad}{_string(str(key))}:")
            lines.append(dump(value, indent + 2).rstrip("\n"))
        else:
            lines.append(f"{pad}{_string(str(key))}: {scalar(value)}")
    return "\n".join(lines) + "\n"
