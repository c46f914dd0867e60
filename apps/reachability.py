"""Reachability of missed Monte-Carlo runs: physics or controller?

A thin wrapper of :func:`deepleng_ctrl.cli.reachability.main` (see that module for the oracle,
the options and the output JSON).  Example::

    python apps/reachability.py /tmp/reach_mc --controllers mpc
"""

import sys

from deepleng_ctrl.cli.reachability import main

if __name__ == "__main__":
    sys.exit(main())
