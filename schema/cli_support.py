"""Exit codes and argument parsing shared by every `town` command (and `town-verify`).

0 success; 1 a verified property is violated (`verify` only); 2 bad data (an input line, a
memory or manifest file, a trace); 3 bad usage. Errors print one line, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import NoReturn

from schema.errors import DataError, UsageError

EXIT_OK, EXIT_VIOLATION, EXIT_DATA, EXIT_USAGE = 0, 1, 2, 3


class Parser(argparse.ArgumentParser):
    """argparse, but usage errors exit with the project's usage code 3."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def run_guarded(command: Callable[[argparse.Namespace], int], args: argparse.Namespace, prog: str) -> int:
    """Run a command, mapping the project's errors to one stderr line and an exit code."""
    try:
        return command(args)
    except DataError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return EXIT_DATA
    except UsageError as err:
        print(f"{prog}: usage error: {err}", file=sys.stderr)
        return EXIT_USAGE
