"""What every ``piezo-rt`` command shares: the default config, loading it, printing JSON.

numpy is not imported here: ``piezo-rt start`` spawns the daemon before it loads anything but the standard
library (tests/test_startup_imports.py); an object can only be numpy's once numpy is loaded.
"""

from __future__ import annotations

import json
import math
import sys


class _NoNumpy:
    ndarray = floating = integer = ()


def _np():
    return sys.modules.get("numpy") or _NoNumpy


def json_default(o):
    np = _np()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def clean(obj):
    """JSON-safe copy: inf/nan become None, private keys (leading _) are dropped."""
    np = _np()
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def print_json(obj):
    print(json.dumps(clean(obj), indent=2, default=json_default))


def setup_logging(verbose=False):
    """The command's (and the daemon's) log: INFO (DEBUG with ``-v``) to stderr."""
    import logging
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")


def guarded(fn, *args, **kwargs):
    """``fn(...)``'s exit code; a piezo_rt error is one line on stderr and its code, Ctrl-C 130."""
    from ..errors import PiezoRtError
    try:
        return fn(*args, **kwargs)
    except PiezoRtError as exc:
        print(f"piezo-rt: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


def load_config(path):
    """The validated config at ``path`` (default: the packaged preset, :func:`piezo_rt.config.default_config`)."""
    from .. import config as C
    return C.load(path or C.default_config())


def require_matplotlib(option="--plot"):
    """Fail early, with the install command, when ``option`` needs matplotlib and it is missing."""
    from ..errors import UsageError
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UsageError(f"{option} needs matplotlib: pip install 'piezo_rt[plot]'") from None
