"""The one exception type for errors a user can cause, and the edge every command runs its body through.

Commands catch :class:`FabScanError` and print its message as one line with a non-zero exit; an
``OSError`` that reaches the edge (a disk that filled, a folder that vanished) is one line too, as are
Ctrl-C (exit 130) and SIGTERM (exit 143). Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno
from collections.abc import Callable

# errors that mean "this file or folder cannot be written" when they reach a command's edge
_WRITE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EISDIR, errno.ENOTDIR, errno.EFBIG,
                 errno.EEXIST, errno.ENOTEMPTY}


class FabScanError(Exception):
    """An error caused by the user's input (file, option, device); its message is one line."""


class FormatError(FabScanError):
    """A file that is missing, unreadable, or not of the expected format/version."""


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that a command's cleanup (``finally``, worker pools,
    temporary files) runs as on Ctrl-C."""


def one_line(text: str) -> str:
    """A message on one line (newlines and runs of blanks become one blank)."""
    return " ".join(str(text).split())


def describe_os_error(e: OSError) -> str:
    """An OSError as one line: ``cannot write X: reason`` for the errors of writing, ``X: reason`` else."""
    reason = e.strerror or str(e) or type(e).__name__
    name = e.filename if e.filename is not None else None
    if name is None:
        return reason
    if e.errno in _WRITE_ERRNOS:
        return f"cannot write {name}: {reason}"
    return f"{name}: {reason}"


def load_modules(*names: str) -> None:
    """Import modules with Ctrl-C held back until they are loaded: some libraries catch every exception
    while importing their optional parts (a KeyboardInterrupt then vanishes and the command runs on), and
    an interrupt inside a JIT compile can leave a library that crashes at exit. A Ctrl-C pressed meanwhile
    arrives when the imports are done, as a KeyboardInterrupt at the command's edge."""
    import importlib
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        for name in names:
            importlib.import_module(name)
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        for name in names:
            importlib.import_module(name)
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def run_user_command(prog: str, fn: Callable[[], int], interrupted: str = "interrupted") -> int:
    """Run a command's body at the user's edge: a :class:`FabScanError` becomes one line
    ``prog: error: ...`` and exit status 2, an ``OSError`` one line and 1, Ctrl-C one line
    ``prog: interrupted`` and 130, SIGTERM one line and 143.

    Every other exception is a bug and keeps its traceback.
    """
    import signal
    import sys
    import threading

    previous = None
    if threading.current_thread() is threading.main_thread():
        def on_term(signum, frame):  # noqa: ANN001
            raise Terminated()

        try:
            previous = signal.signal(signal.SIGTERM, on_term)
        except (ValueError, OSError):
            previous = None
    try:
        return fn()
    except FabScanError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{prog}: error: {one_line(describe_os_error(e))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
    except Terminated:
        print(f"{prog}: terminated", file=sys.stderr)
        return 143
    finally:
        if previous is not None:
            try:
                signal.signal(signal.SIGTERM, previous)
            except (ValueError, OSError):
                pass
