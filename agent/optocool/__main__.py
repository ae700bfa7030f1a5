"""``python -m optocool``: the ``optocool`` command line (:mod:`optocool.cli`)."""

import sys

from optocool.cli import main

sys.exit(main())
