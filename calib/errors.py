"""The one exception type for errors a user can cause.

Commands catch :class:`FabScanError` and print its message as one line with a
non-zero exit; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class FabScanError(Exception):
    """An error caused by the user's input (file, option, device); its message is one line."""


class FormatError(FabScanError):
    """A file that is missing, unreadable, or not of the expected format/version."""
