"""Build the optocool plant FMU: a thin script over :mod:`optocool_plant.build` (same as
``optocool build-fmu``).

    python build/build_fmu.py [--preset four_mode_linear] [--batch 1] [--binary native|stock] [--out DIR]
"""

import sys

from optocool_plant.build import main

if __name__ == "__main__":
    sys.exit(main())
