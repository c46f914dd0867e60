"""Small pieces every sub-command shares: comma-separated lists and one way to run a parsed
command (a bad input is an error message and exit status 2, never a traceback)."""

from __future__ import annotations

import sys

__all__ = ["csv_list", "run_command"]


def csv_list(text: str) -> list:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [t.strip() for t in text.split(",") if t.strip()]


def run_command(func, args, name: str) -> int:
    """``func(args)`` as an exit status: 0 (or what it returns); 2 with ``name: error: ...``
    on stderr for a ValueError, a file-system error of the user's paths (not found, exists,
    a folder where a file belongs or the other way round, no permission) or a ``--scheduler``
    that cannot run the campaign (:class:`~deepleng_ctrl.studies.campaign.ClusterUnavailable`;
    other connection errors keep their traceback); 130 on Ctrl-C."""
    try:
        return int(func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
            PermissionError, ConnectionError) as exc:
        if isinstance(exc, ConnectionError) and not _cluster_unavailable(exc):
            raise
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


def _cluster_unavailable(exc: ConnectionError) -> bool:
    """Whether ``exc`` is the campaign's "this cluster cannot run it" (imported only then:
    the campaign module pulls in the simulator)."""
    from ..studies.campaign import ClusterUnavailable

    return isinstance(exc, ClusterUnavailable)
