"""What every command's argument parsing shares: one-line usage errors and checked number types.

A bad option is one line ``prog: error: ...`` and exit status 2, like every other user error (argparse's own
errors print the whole usage first); numbers are checked for range and finiteness while parsing, before any
device moves or any file is created.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import NoReturn


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line naming ``--help`` (its sub-commands' parsers too)."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def number(minimum: float | None = None, maximum: float | None = None, positive: bool = False,
           what: str = "") -> Callable[[str], float]:
    """An argparse type: a finite float (``nan``, ``inf`` refused), > 0 with ``positive``, within bounds."""
    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number{what and ' of ' + what}, got '{text}'") from None
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"expected a finite number, got '{text}'")
        if positive and not x > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        if minimum is not None and x < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum:g}, got {text}")
        if maximum is not None and x > maximum:
            raise argparse.ArgumentTypeError(f"must be at most {maximum:g}, got {text}")
        return x

    parse.__name__ = "number"
    return parse


def integer(minimum: int | None = None, maximum: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer within ``[minimum, maximum]``."""
    def parse(text: str) -> int:
        try:
            i = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got '{text}'") from None
        if minimum is not None and i < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {text}")
        if maximum is not None and i > maximum:
            raise argparse.ArgumentTypeError(f"must be at most {maximum}, got {text}")
        return i

    parse.__name__ = "integer"
    return parse
