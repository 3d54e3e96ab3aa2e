"""Exit codes and argument parsing shared by every `town` command (and `town-verify`).

0 success; 1 a verified property is violated (`verify` only); 2 bad data (an input line, a
memory or manifest file, a trace); 3 bad usage. Errors print one line, never a traceback.
141 (128 + SIGPIPE, what a shell reports for `yes | head`): whoever read stdout closed it
early (`town-verify traces/ | head`); the command stops quietly.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import NoReturn

from schema.errors import DataError, UsageError

EXIT_OK, EXIT_VIOLATION, EXIT_DATA, EXIT_USAGE = 0, 1, 2, 3
EXIT_BROKEN_PIPE = 128 + 13  # 128 + SIGPIPE


class Parser(argparse.ArgumentParser):
    """argparse, but usage errors exit with the project's usage code 3."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def stdout_closed() -> int:
    """After a `BrokenPipeError` on stdout: point stdout at /dev/null, so that the interpreter's
    final flush cannot fail again (the Python docs' recipe, `signal` module); returns 141."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout has no file descriptor (captured): nothing to redirect
        pass
    finally:
        os.close(devnull)
    return EXIT_BROKEN_PIPE


# Control characters but tab (a newline in a file name, a field value) printed escaped: an error stays one line.
_ESCAPES = {code: repr(chr(code))[1:-1] for code in (*range(9), *range(10, 32), 127)}


def one_line(message: object) -> str:
    """`str(message)` with its control characters escaped (`\\n`, `\\x1b`, ...): always one line."""
    return str(message).translate(_ESCAPES)


def run_guarded(command: Callable[[argparse.Namespace], int], args: argparse.Namespace, prog: str) -> int:
    """Run a command, mapping the project's errors to one stderr line and an exit code, and a
    closed stdout (`| head`) to a quiet exit 141."""
    try:
        code = command(args)
        sys.stdout.flush()  # a pipe closed after the last print fails here, not at interpreter exit
        return code
    except BrokenPipeError:
        return stdout_closed()
    except DataError as err:
        print(f"{prog}: error: {one_line(err)}", file=sys.stderr)
        return EXIT_DATA
    except UsageError as err:
        print(f"{prog}: usage error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
