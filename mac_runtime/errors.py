"""Errors that a command-line tool turns into one line `error: ...` and exit status 2."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from functools import wraps
from typing import NoReturn, TypeVar

EXIT_USAGE = 2


class UserError(Exception):
    """Bad input from the user: say what was wrong, where, and what to do. No traceback."""


class UsageErrorParser(argparse.ArgumentParser):
    """argparse whose bad-usage errors are one `error: ...` line and exit 2, like every
    other bad input, instead of a usage block. Subcommand parsers inherit it."""

    def error(self, message: str) -> NoReturn:
        raise UserError(f"{message}; see {self.prog} --help")


F = TypeVar("F", bound=Callable[..., int])


def cli_errors(main: F) -> F:
    """Wrap a CLI entry point: a UserError becomes one line on stderr and exit 2."""

    @wraps(main)
    def wrapper(*args, **kwargs):  # type: ignore[no-untyped-def]
        try:
            return main(*args, **kwargs)
        except UserError as error:
            print(f"error: {error}", file=sys.stderr)
            return EXIT_USAGE

    return wrapper  # type: ignore[return-value]
