"""``python -m piezo_rt.cli``: the ``piezo-rt`` command line."""

import sys

from .main import main

sys.exit(main())
