"""The ``piezo-rt`` command line (:func:`main`).

The daemon and the tools use small matrices: a BLAS thread pool only costs (expm of a 3x3 took 8-12 ms instead
of 0.2 ms on a loaded 2-core machine) and spins beside the hard loop. The command line sets that before numpy
loads (a library user's process, e.g. a notebook with the client, keeps its own settings).
"""

import os as _os

#: environment the command line (the daemon, the tools) sets before numpy loads, unless already set
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
for _var, _value in SINGLE_THREAD_ENV.items():
    _os.environ.setdefault(_var, _value)

from .main import main  # noqa: E402,F401
