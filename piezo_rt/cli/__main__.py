"""``python -m piezo_rt.cli``: the ``piezo-rt`` command line."""

import sys

from . import main

sys.exit(main())
