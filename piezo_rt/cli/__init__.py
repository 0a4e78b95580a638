"""The ``piezo-rt`` command line (:func:`main`: :mod:`.gate` spawns ``start``'s daemon first, :mod:`.parser`
parses and runs the command).

The daemon and the tools use small matrices: a BLAS thread pool only costs (expm of a 3x3 took 8-12 ms instead
of 0.2 ms on a loaded 2-core machine) and spins beside the hard loop. The command line sets that before numpy
loads (a library user's process, e.g. a notebook with the client, keeps its own settings).
"""

import os as _os
import sys as _sys

#: environment the command line (the daemon, the tools) sets before numpy loads, unless already set
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
for _var, _value in SINGLE_THREAD_ENV.items():
    _os.environ.setdefault(_var, _value)

from .gate import GATED, Spawned  # noqa: E402


def main(argv=None):
    """``piezo-rt ARGS``: the exit code. ``start`` spawns its daemon before anything else is loaded.

    Run as the process (``argv`` None), ``start`` ends with ``os._exit`` once its output is flushed: the
    interpreter's own teardown of numpy and the config's modules took 70-90 ms after the last line.
    """
    process = argv is None
    argv = _sys.argv[1:] if argv is None else list(argv)
    if argv == [GATED]:
        from .daemon import run_gated
        return run_gated()
    spawned = Spawned() if argv[:1] == ["start"] else None
    try:
        from .parser import main as run
        code = run(argv, spawned)
    finally:
        if spawned is not None:
            spawned.close()
    if process and spawned is not None:
        _sys.stdout.flush()
        _sys.stderr.flush()
        _os._exit(code)
    return code
