"""piezo_rt: real-time output-feedback sliding-mode control of a piezo stage.

Yeh, Pan & Shen, "Model-Free Output-Feedback Sliding-Mode Control Design for
Piezo-Actuated Stage", Machines 2023, 11, 152: an LTR observer (eqs. 16-17)
estimates the tracking error's derivatives, a boundary-layer SMC law (eq. 27)
drives a PI E-503 amplifier through an NI 6346, the stage position comes from a
PI E-509 sensor module. See README.md.

``from piezo_rt import Client`` talks to a running daemon (:class:`piezo_rt.daemon.client.Client`);
it is imported on first use, so ``import piezo_rt`` stays cheap; the client itself loads the standard
library and numpy only, and changes no environment variable (the command line limits BLAS threads:
:data:`piezo_rt.cli.SINGLE_THREAD_ENV`).
"""

__version__ = "0.1.0"
__all__ = ["Client", "__version__"]


def __getattr__(name):
    if name == "Client":
        from .daemon.client import Client
        return Client
    raise AttributeError(f"module 'piezo_rt' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + ["Client"])
