"""deepleng: plan, track, compare and watch agile maneuvers of the DeepLeng AUV.

The ``deepleng`` command: one module per sub-command, each exposing ``register(subparsers)``
that adds a parser whose ``func(args) -> int`` runs it.

* ``info``          vehicle parameters and a short passive-drift simulation (:mod:`.info`)
* ``plan``          trajectory optimization (:mod:`.plan`)
* ``view``          meshcat playback and HTML export (:mod:`.view`)
* ``compare``       controller comparison (:mod:`.compare`)
* ``run``           the main job: plan, track, compare, report (:mod:`.run`)
* ``reachability``  could the missed runs of a comparison have reached the goal (:mod:`.reachability`)
* ``sweep``         robustness map over a grid of mismatch x current x ... (:mod:`.sweep`)
"""

from __future__ import annotations

import argparse
import sys

from . import compare, info, plan, reachability, run, sweep, view

__all__ = ["main", "build_parser"]

_SUBCOMMANDS = (info, plan, view, compare, run, reachability, sweep)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="deepleng", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in _SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"deepleng {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"deepleng {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
