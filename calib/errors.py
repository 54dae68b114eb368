"""The one exception type for errors a user can cause.

Commands catch :class:`FabScanError` and print its message as one line with a
non-zero exit; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from collections.abc import Callable


class FabScanError(Exception):
    """An error caused by the user's input (file, option, device); its message is one line."""


class FormatError(FabScanError):
    """A file that is missing, unreadable, or not of the expected format/version."""


def run_user_command(prog: str, fn: Callable[[], int], interrupted: str = "interrupted") -> int:
    """Run a command's body at the user's edge: a :class:`FabScanError` becomes one line
    ``prog: error: ...`` and exit status 2, Ctrl-C one line ``prog: interrupted`` and 130.

    Every other exception is a bug and keeps its traceback.
    """
    import sys

    try:
        return fn()
    except FabScanError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
