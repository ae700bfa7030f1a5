"""``python -m optocool.cli``: the ``optocool`` command line (as ``python -m optocool``)."""

import sys

from optocool.cli import main

sys.exit(main())
