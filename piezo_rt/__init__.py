"""piezo_rt: real-time output-feedback sliding-mode control of a piezo stage.

Yeh, Pan & Shen, "Model-Free Output-Feedback Sliding-Mode Control Design for
Piezo-Actuated Stage", Machines 2023, 11, 152: an LTR observer (eqs. 16-17)
estimates the tracking error's derivatives, a boundary-layer SMC law (eq. 27)
drives a PI E-503 amplifier through an NI 6346, the stage position comes from a
PI E-509 sensor module. See README.md.

``from piezo_rt import Client`` talks to a running daemon (:class:`piezo_rt.daemon.client.Client`);
it is imported on first use, so ``import piezo_rt`` stays cheap.
"""

import os as _os

# The kernels and the design math use small matrices: a BLAS thread pool only costs (expm of a 3x3 took
# 8-12 ms instead of 0.2 ms on a loaded 2-core machine) and spins beside the hard loop. Set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
__all__ = ["Client", "__version__"]


def __getattr__(name):
    if name == "Client":
        from .daemon.client import Client
        return Client
    raise AttributeError(f"module 'piezo_rt' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + ["Client"])
