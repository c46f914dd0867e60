"""Compare open-loop, TVLQR and QP-tracker execution of the planned maneuvers.

A thin wrapper of ``deepleng compare`` (see :mod:`deepleng_ctrl.cli.compare` for the options,
the output folder and the ``results.json`` schema).  Example::

    python apps/compare_controllers.py --scenarios nominal,combined --seeds 10 --out out/compare
"""

import sys

from deepleng_ctrl.cli.compare import main

if __name__ == "__main__":
    sys.exit(main())
