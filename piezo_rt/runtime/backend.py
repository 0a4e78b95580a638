"""The hardware interface of the hard loop: one protocol that the simulated and the NI-DAQmx backend implement.

A backend owns the DAQ (or the simulated stage) and hands the compiled loop two
state vectors. The loop calls its compiled I/O, chosen by ``kind``
(:data:`~piezo_rt.runtime.layout.BACKEND_SIM`, ``BACKEND_DAQMX``)::

    wait(bi, bf) -> status       # next clock edge; bi[IO_LATE] = late/missed edges of this cycle
    read(bi, bf) -> volts        # the AI sample of this edge; bi[IO_STATUS] = status (NaN on error)
    write(bi, bf, v) -> status   # the AO value, active from the next edge

Statuses follow DAQmx: 0 ok, > 0 warning, < 0 error. The daemon calls only the
methods below and never looks inside a backend (ros2_control's hardware
interfaces, with the simulator behind the same interface as the hardware).
"""

from __future__ import annotations

import abc

import numpy as np

from ..errors import DriverError
from .layout import IO_RESERVED


class Backend(abc.ABC):
    """A DAQ behind the hard loop's I/O protocol.

    Attributes
    ----------
    kind : int
        ``BACKEND_SIM`` or ``BACKEND_DAQMX``: the loop's I/O dispatch.
    BI_SIZE, BF_SIZE : int
        Lengths of the state vectors ``open`` returns.
    """

    kind: int
    BI_SIZE: int
    BF_SIZE: int

    @abc.abstractmethod
    def open(self):
        """Configure and start the I/O. Returns ``(kind, bi, bf)`` for the hard loop."""

    def start_clock(self):
        """Start the sample clock, right before the loop's first wait (default: it runs already)."""

    @abc.abstractmethod
    def write_zero_on_demand(self):
        """Put 0 V on the amplifier input at once, outside the clocked loop (after it died)."""

    @abc.abstractmethod
    def close(self):
        """Release the I/O (idempotent)."""

    def checked(self, bi, bf):
        """``(kind, bi, bf)`` after checking the state vectors' types and sizes (before any compiled code)."""
        for name, a, dtype, size in (("bi", bi, np.int64, self.BI_SIZE), ("bf", bf, np.float64, self.BF_SIZE)):
            if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.ndim == 1 and a.shape[0] >= size
                    and a.flags.c_contiguous and size > IO_RESERVED):
                raise DriverError(f"{type(self).__name__}.open: {name} must be a contiguous {np.dtype(dtype)} "
                                  f"vector of at least {size} entries")
        return self.kind, bi, bf
