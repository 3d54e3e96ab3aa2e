"""The project's error tree.

Every error `town` raises on purpose roots in `TownError`. The tree splits by who is at fault:
`DataError` for bad untrusted input (a trace, a memory file, an input line), `UsageError` for a
caller's misuse (an unknown renderer name, a missing option). The CLI maps the first branch to
exit code 2 and the second to exit code 3. Messages always say where (file, line, field).

Every error in the tree pickles with its type, its fields and its message, so a worker process
can raise it and the parent re-raise it unchanged (`multiprocessing` pickles what workers raise).
"""

from __future__ import annotations

from typing import Any


def _restore(cls: type[TownError], args: tuple[Any, ...]) -> TownError:
    """Unpickle one error: the instance with its message args, without running `__init__`.

    Its fields come back as pickle state (`__dict__`), set after this returns.
    """
    err = cls.__new__(cls)
    err.args = args
    return err


class TownError(Exception):
    """Root of every error the project raises deliberately."""

    def __reduce__(self) -> tuple[Any, ...]:
        # Exception pickles as cls(*self.args), but our constructors take fields, not the message:
        # rebuild from the message args and the fields instead, so no subclass needs its own hook.
        return (_restore, (type(self), self.args), self.__dict__)


class DataError(TownError):
    """Bad untrusted data: a trace, a memory file, an input file. CLI exit code 2."""


class UsageError(TownError):
    """A caller's misuse: unknown names, contradictory options. CLI exit code 3."""


class InputRecordError(DataError):
    """One record of an input file (JSONL, text) is unusable."""

    def __init__(self, path: str, line: int, field: str, problem: str) -> None:
        self.path, self.line, self.field, self.problem = path, line, field, problem
        where = f"{path}:{line}" if line > 0 else path  # line 0: the file as a whole
        super().__init__(f"{where}: field '{field}': {problem}")


class FileFieldError(DataError):
    """A data file (memory, manifest) is unreadable or one of its fields is wrong."""

    def __init__(self, path: str, field: str, problem: str) -> None:
        self.path, self.field, self.problem = path, field, problem
        super().__init__(f"{path}: field '{field}': {problem}")


class MemoryFileError(FileFieldError):
    """A memory file is unreadable or does not match the memory format."""


class ManifestFileError(FileFieldError):
    """A routing manifest file is unreadable or does not match the manifest format."""


class TraceError(DataError):
    """A trace file is unreadable, truncated, or does not match the trace schema."""

    def __init__(self, path: str, where: str, problem: str) -> None:
        self.path, self.where, self.problem = path, where, problem
        super().__init__(f"{path}: {where}: {problem}")


class TraceTruncatedError(TraceError):
    """The trace ends mid-record: the writer was killed or the file was cut."""


class SchemaVersionError(TraceError):
    """The trace was written with a schema version this reader does not read."""


class UnknownNameError(UsageError):
    """A name (renderer, method, profile, encoder, ...) is not in its registry."""

    def __init__(self, what: str, name: str, known: list[str]) -> None:
        import difflib

        self.what, self.name, self.known = what, name, known
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        super().__init__(f"unknown {what} '{name}' (known: {', '.join(known)}){hint}")


class PromptLockError(UsageError):
    """A policy wrapper was asked to act with a prompt other than the episode's resolved prompt."""


class NonFiniteActionError(DataError):
    """A policy returned NaN or an infinity in an action: bad data from the policy, not the caller's misuse."""

    def __init__(self, episode_id: str, t: int, index: int, value: float) -> None:
        self.episode_id, self.t, self.index, self.value = episode_id, t, index, value
        super().__init__(
            f"episode {episode_id}: step t={t}: field 'action[{index}]': expected a finite number,"
            f" the policy returned {value}"
        )
