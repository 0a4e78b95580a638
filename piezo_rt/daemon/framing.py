"""The control socket's wire format: one JSON object per line, bounded, validated before any handler sees it.

Protocol
--------
One request object per line (UTF-8, ``\\n``-terminated, at most :data:`MAX_LINE`
bytes), exactly one reply object per line, several requests per connection. A
request is a JSON object with a string ``"cmd"`` and no key twice; replies carry ``"ok"``:
``{"ok": true, ...}`` or ``{"ok": false, "error": "<reason>"}``. Malformed requests
(invalid UTF-8 or JSON, nested deeper than :data:`MAX_DEPTH`, an integer beyond
Python's ``int_max_str_digits``, a key given twice in an object, not an object, no string ``cmd``,
over-long line) are answered by the server (:mod:`piezo_rt.daemon.server`) *before*
the handler is called. An over-long line is discarded up to its newline and answered
(the connection stays in sync); past :data:`MAX_DISCARD` bytes it is answered and the
connection closed. NaN/inf in replies are sent as ``null``.
"""

from __future__ import annotations

import json
import math
import re
import sys

from ..errors import RequestError

__all__ = ["MAX_LINE", "MAX_DEPTH", "MAX_DISCARD", "MAX_REPLY", "encode_line", "error_line", "parse_request",
           "refusal"]

#: Maximum request/reply line length in bytes (newline excluded).
MAX_LINE = 64 * 1024
#: Deepest nesting of arrays/objects in a request.
MAX_DEPTH = 32
#: Bytes of one over-long line discarded before the server answers and closes.
MAX_DISCARD = 16 * MAX_LINE
#: Longest reply line the client reads.
MAX_REPLY = 16 * MAX_LINE
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\[\s\S])*(?:"|\\?\Z)')   # always matches at a quote: linear
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")


def refusal(reply: dict) -> RequestError:
    """The :class:`RequestError` of an ``{"ok": false, ...}`` reply (its ``error``, ``key`` and ``allowed``)."""
    return RequestError(str(reply.get("error", "request failed")), key=reply.get("key"), allowed=reply.get("allowed"))


def _finite(obj):
    """Replace NaN/inf (not valid JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def encode_line(obj: dict) -> bytes:
    """One strict-JSON line (NaN/inf become null)."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)
    return text.encode("utf-8") + b"\n"


def error_line(text: str) -> bytes:
    """One ``{"ok": false, "error": text}`` reply line."""
    return encode_line({"ok": False, "error": text})


def _too_deep(line: bytes, limit: int = MAX_DEPTH) -> bool:
    """Whether arrays/objects in ``line`` nest deeper than ``limit`` (brackets in strings ignored); linear time."""
    if line.count(b"[") + line.count(b"{") <= limit:
        return False
    depth = 0
    for b in _JSON_STRING.sub(b"", line).translate(None, _NOT_BRACKET):
        if b == 0x5B or b == 0x7B:                 # [ {
            depth += 1
            if depth > limit:
                return True
        else:
            depth -= 1
    return False


def _unique_keys(pairs: list) -> dict:
    """``object_pairs_hook`` refusing a key given twice (``{"cmd":"status","cmd":"stop"}`` must not stop)."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise RequestError(f"bad request: key {dup!r} given twice in an object")
    return obj


def parse_request(line: bytes) -> dict:
    """Validate one request line (newline stripped).

    Parameters
    ----------
    line : bytes

    Returns
    -------
    dict
        The request object.

    Raises
    ------
    RequestError
        With a clear reason if the line is not a valid request.
    """
    if len(line) > MAX_LINE:
        raise RequestError(f"request line exceeds {MAX_LINE} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not valid UTF-8 ({exc.reason} at byte {exc.start})")
    if _too_deep(line):
        raise RequestError(f"bad request: arrays/objects nested deeper than {MAX_DEPTH}")
    try:
        obj = json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise RequestError(f"invalid JSON: {exc.msg} at column {exc.colno}")
    except ValueError:          # an integer beyond int_max_str_digits
        raise RequestError(f"bad request: an integer of more than {sys.get_int_max_str_digits()} digits")
    except RecursionError:      # not reached after _too_deep; kept as a guard
        raise RequestError(f"bad request: arrays/objects nested deeper than {MAX_DEPTH}")
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object, got {type(obj).__name__}")
    if "cmd" not in obj:
        raise RequestError('request has no "cmd" field')
    if not isinstance(obj["cmd"], str):
        raise RequestError('"cmd" must be a string')
    return obj
