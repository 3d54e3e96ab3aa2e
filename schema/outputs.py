"""Writing every output of every command so that no command destroys or corrupts evidence.

The rules (DESIGN.md, "Evidence rules"), and how this module keeps them:

- An output is written to a temporary file in its destination's folder,
  `.<name>.<random>.partial`, flushed and fsynced, then moved into place (`StagedFile`,
  `write_text`, `write_bytes`). A reader never sees a half-written output under its real name.
- Without `force` the move is an exclusive creation (`os.link`, then the temporary name is
  removed): of two runs to one destination exactly one succeeds, the other gets
  `OutputExistsError`. With `force` it is `os.replace`, done only once the new file is complete:
  a run killed before that leaves the old file byte-identical.
- An output is never an input: `check_file_output` compares `os.path.realpath` and, when both
  exist, `os.path.samefile`; a folder output must not hold an input either.
- An odd destination (a missing parent folder, a folder where a file is expected, a file where a
  folder is expected, a place that cannot be written such as `/proc/x`) is an `OutputError`: one
  line, exit 3, never a traceback.
- A folder output (`StagedFolder`) is built in a temporary folder beside it and renamed into
  place; an existing non-empty folder is replaced only with `force` (atomically exchanged where
  the kernel can, `renameat2(RENAME_EXCHANGE)`), an empty one is taken over.
- A trace is written incrementally (`StreamedFile`, used by `TraceWriter`). Its format says
  itself whether it is complete (the `trace_end` record and the MCAP footer), so where nothing
  is to be replaced it is streamed straight into its destination, created exclusively: a killed
  writer leaves the truncated trace where `town verify` flags it (exit 2) and `town trace
  recover` rewrites it. Where a file is to be replaced (`force`), the trace is streamed into
  `.<name>.<random>.partial` and renamed over the old file on a clean close; a killed or aborted
  run leaves the old file intact and its own records under that partial name (recoverable by
  naming it explicitly; folder searches skip `*.partial`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from schema.errors import UsageError

StrPath = str | os.PathLike[str]
# Temporary outputs end in this; folder searches for traces skip any path component that does.
PARTIAL_SUFFIX = ".partial"


class OutputError(UsageError):
    """An output path that cannot be written as asked (CLI exit code 3)."""

    def __init__(self, path: StrPath, problem: str) -> None:
        self.path, self.problem = os.fspath(path), problem
        super().__init__(f"{self.path}: {problem}")


class OutputExistsError(OutputError):
    """The output exists and `--force` was not given (or another run created it first)."""

    def __init__(self, path: StrPath, what: str = "overwrite") -> None:
        self.path, self.problem = os.fspath(path), f"exists; pass --force to {what} it"
        UsageError.__init__(self, f"{self.path} exists; pass --force to {what} it")


def is_partial(path: StrPath) -> bool:
    """Whether `path` names a temporary output (or lies inside one): `*.partial`."""
    return any(part.endswith(PARTIAL_SUFFIX) for part in Path(path).parts)


# ---------------------------------------------------------------------------------------------
# Checks, before anything is written
# ---------------------------------------------------------------------------------------------


def _same(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (or cannot be stat'ed): not the same file
        return False


def _inside(inner: str, folder: str) -> bool:
    outer = os.path.realpath(folder)
    return os.path.realpath(inner).startswith(outer.rstrip(os.sep) + os.sep)


def refuse_inputs(dest: StrPath, inputs: Iterable[StrPath | None], *, folder: bool = False) -> None:
    """Raise OutputError if `dest` is one of `inputs` (or, for a folder output, holds one)."""
    out = os.fspath(dest)
    for given in inputs:
        if given is None or os.fspath(given) in ("", "-"):
            continue
        src = os.fspath(given)
        if _same(out, src):
            raise OutputError(out, f"is also an input ({src}); an output never replaces an input")
        if folder and _inside(src, out):
            raise OutputError(out, f"holds the input {src}; an output folder never holds an input")


def distinct_outputs(*outputs: StrPath | None) -> None:
    """Raise OutputError if two of the given outputs name one file."""
    named = [os.fspath(o) for o in outputs if o is not None and os.fspath(o) != "-"]
    for i, a in enumerate(named):
        for b in named[i + 1 :]:
            if _same(a, b):
                raise OutputError(b, f"is named for two outputs ({a} and {b})")


def _check_parent(dest: Path) -> Path:
    parent = dest.parent
    if not parent.exists():
        raise OutputError(dest, f"no such folder {parent}")
    if not parent.is_dir():
        raise OutputError(dest, f"{parent} is not a folder")
    # Found now rather than after a long run: a folder nothing can be created in (read-only, /proc).
    try:
        os.rmdir(tempfile.mkdtemp(dir=parent, prefix=f".{dest.name}.probe.", suffix=PARTIAL_SUFFIX))
    except OSError as err:
        raise OutputError(dest, f"cannot write: {err.strerror or err}") from err
    return parent


def check_file_output(dest: StrPath, *, force: bool = False, inputs: Iterable[StrPath | None] = ()) -> Path:
    """`dest` may be written as a file: not an input, in an existing folder, not a folder, and
    absent unless `force` (then only a regular file is replaced). Returns it as a Path."""
    path = Path(dest)
    refuse_inputs(path, inputs)
    _check_parent(path)
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return path
    except OSError as err:
        raise OutputError(path, f"cannot write: {err.strerror or err}") from err
    if stat.S_ISDIR(mode) or path.is_dir():
        raise OutputError(path, "is a folder, expected a file")
    if not force:
        raise OutputExistsError(path)
    if not stat.S_ISREG(mode):
        # Replacing a device, a pipe or a symbolic link with a regular file is never what --force means.
        raise OutputError(path, "is not a regular file; --force replaces regular files only")
    return path


def _nonempty_dir(path: Path) -> bool:
    with os.scandir(path) as entries:
        return any(True for _ in entries)


def check_folder_output(dest: StrPath, *, force: bool = False, inputs: Iterable[StrPath | None] = (),
                        allow_nonempty: bool = False) -> Path:  # fmt: skip
    """`dest` may be written as a folder: not an input and holding none, its parent an existing
    folder, not a file; an existing non-empty folder only with `force` (or `allow_nonempty`, for
    outputs that add named files to a folder and check those themselves). Returns it as a Path."""
    path = Path(dest)
    refuse_inputs(path, inputs, folder=True)
    _check_parent(path)
    if path.is_symlink():
        raise OutputError(path, "is a symbolic link; name the folder itself")
    if path.exists() and not path.is_dir():
        raise OutputError(path, "is a file, expected a folder")
    if path.is_dir() and not (force or allow_nonempty) and _nonempty_dir(path):
        raise OutputExistsError(path, "replace")
    return path


# ---------------------------------------------------------------------------------------------
# Moving into place
# ---------------------------------------------------------------------------------------------


def _fsync_path(path: StrPath, *, folder: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if folder else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(path: StrPath) -> None:
    # Some file systems cannot fsync a folder; the rename itself has happened all the same.
    with contextlib.suppress(OSError):
        _fsync_path(path, folder=True)


def publish(tmp: StrPath, dest: StrPath, *, force: bool) -> Path:
    """fsync the complete file `tmp` and move it to `dest` (same file system): exclusively without
    `force` (OutputExistsError if `dest` appeared meanwhile), by `os.replace` with it."""
    tmp, out = os.fspath(tmp), Path(dest)
    try:
        _fsync_path(tmp)
        if force:
            os.replace(tmp, out)
        else:
            _link_exclusive(tmp, out)
            os.unlink(tmp)
    except OutputError:
        raise
    except OSError as err:
        raise OutputError(out, f"cannot write: {err.strerror or err}") from err
    _fsync_folder(out.parent)
    return out


def _link_exclusive(tmp: str, out: Path) -> None:
    try:
        os.link(tmp, out)
    except FileExistsError:
        raise OutputExistsError(out) from None
    except OSError as err:
        if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        # A file system without hard links: claim the name exclusively, then replace the claim.
        try:
            os.close(os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
        except FileExistsError:
            raise OutputExistsError(out) from None
        os.replace(tmp, out)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# mkstemp and mkdtemp make private (0600, 0700) entries; an output gets the mode `open` would give it.
def _mkstemp(dest: Path) -> str:
    try:
        fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=PARTIAL_SUFFIX)
    except OSError as err:
        raise OutputError(dest, f"cannot write: {err.strerror or err}") from err
    try:
        os.fchmod(fd, 0o666 & ~_umask())
    finally:
        os.close(fd)
    return tmp


def _mkdtemp(dest: Path) -> str:
    try:
        folder = tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=PARTIAL_SUFFIX)
    except OSError as err:
        raise OutputError(dest, f"cannot write: {err.strerror or err}") from err
    os.chmod(folder, 0o777 & ~_umask())
    return folder


class StagedFile:
    """One output file, written at `path` (a temporary name beside `dest`) and moved into place by `commit`.

    As a context manager it commits on a normal exit and discards the temporary file on an
    exception, so a failed run leaves nothing behind and never touches `dest`.
    `fresh_name=True` gives a `path` that does not exist yet (inside a private temporary folder
    beside `dest`), for writers such as DuckDB that refuse to open an empty file.
    """

    def __init__(self, dest: StrPath, *, force: bool = False, inputs: Iterable[StrPath | None] = (),
                 fresh_name: bool = False) -> None:  # fmt: skip
        self.dest = check_file_output(dest, force=force, inputs=inputs)
        self.force = force
        self._folder: Path | None = None
        if fresh_name:
            self._folder = Path(_mkdtemp(self.dest))
            self.path = self._folder / self.dest.name
        else:
            self.path = Path(_mkstemp(self.dest))

    def commit(self) -> Path:
        """fsync the temporary file and move it to `dest`; returns `dest`."""
        try:
            return publish(self.path, self.dest, force=self.force)
        finally:
            self.discard()

    def discard(self) -> None:
        """Remove the temporary file (and its private folder); `dest` is untouched."""
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
        else:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> StagedFile:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def write_bytes(dest: StrPath, data: bytes, *, force: bool = False, inputs: Iterable[StrPath | None] = ()) -> Path:
    """Write `data` to `dest` by the rules above; returns `dest`."""
    with StagedFile(dest, force=force, inputs=inputs) as staged:
        staged.path.write_bytes(data)
    return staged.dest


def write_text(dest: StrPath, text: str, *, force: bool = False, inputs: Iterable[StrPath | None] = ()) -> Path:
    """Write `text` (UTF-8) to `dest` by the rules above; returns `dest`."""
    return write_bytes(dest, text.encode("utf-8"), force=force, inputs=inputs)


# ---------------------------------------------------------------------------------------------
# Outputs written incrementally (traces)
# ---------------------------------------------------------------------------------------------


class StreamedFile:
    """A self-delimiting output written incrementally (a trace): `file` is open for writing.

    Nothing to replace: `file` is `dest` itself, created exclusively (OutputExistsError if it
    exists), so what a killed writer flushed is where readers look. Replacing an existing file
    (`force`): `file` is `.<name>.<random>.partial` beside it, renamed over `dest` by `commit`.
    """

    def __init__(self, dest: StrPath, *, force: bool = False, inputs: Iterable[StrPath | None] = ()) -> None:
        self.dest = check_file_output(dest, force=force, inputs=inputs)
        self.force = force
        self.staged: Path | None = None
        self.file: BinaryIO
        try:
            self.file = open(self.dest, "xb")  # noqa: SIM115 (closed by commit or abort)
        except FileExistsError:
            if not force:
                raise OutputExistsError(self.dest) from None
            self.staged = Path(_mkstemp(self.dest))
            self.file = open(self.staged, "wb")  # noqa: SIM115
        except OSError as err:
            raise OutputError(self.dest, f"cannot write: {err.strerror or err}") from err

    @property
    def path(self) -> Path:
        """The file being written: `dest`, or the partial file that will replace it."""
        return self.staged or self.dest

    def commit(self) -> Path:
        """Flush, fsync and close; a staged file then replaces `dest`. Returns `dest`."""
        self._close(sync=True)
        if self.staged is not None:
            publish(self.staged, self.dest, force=True)
        return self.dest

    def abort(self) -> Path:
        """Flush and close, keeping what was written: at `dest` when it was written in place, else
        at the partial name beside the old, intact `dest`. Returns where it stays."""
        self._close(sync=True)
        return self.path

    def discard(self) -> None:
        """Close and remove what was written (for a writer that failed before writing anything)."""
        self._close(sync=False)
        self.path.unlink(missing_ok=True)

    def _close(self, *, sync: bool) -> None:
        if self.file.closed:
            return
        try:
            self.file.flush()
            if sync:
                os.fsync(self.file.fileno())
        finally:
            self.file.close()


# ---------------------------------------------------------------------------------------------
# Folder outputs
# ---------------------------------------------------------------------------------------------

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: str, b: str) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the kernel or libc cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), b)


def _fsync_tree(root: Path) -> None:
    for folder, _, files in os.walk(root):
        for name in files:
            _fsync_path(os.path.join(folder, name))
        _fsync_folder(folder)


class StagedFolder:
    """One output folder, built at `path` (a temporary folder beside `dest`) and renamed into place by `commit`.

    Without `force`, `dest` must be absent or empty (checked now, and again by the rename, so
    that of two runs one wins); with it, an existing `dest` is swapped out once the new folder is
    complete, then removed. As a context manager it commits on a normal exit and removes the
    temporary folder on an exception: a failed run leaves no folder behind.
    """

    def __init__(self, dest: StrPath, *, force: bool = False, inputs: Iterable[StrPath | None] = ()) -> None:
        self.dest = check_folder_output(dest, force=force, inputs=inputs)
        self.force = force
        self.path = Path(_mkdtemp(self.dest))

    def commit(self) -> Path:
        """fsync the new folder's files and rename it to `dest`; returns `dest`."""
        try:
            _fsync_tree(self.path)
            self._move()
        except OSError as err:
            raise OutputError(self.dest, f"cannot write: {err.strerror or err}") from err
        finally:
            self.discard()
        _fsync_folder(self.dest.parent)
        return self.dest

    def _move(self) -> None:
        new, out = os.fspath(self.path), os.fspath(self.dest)
        try:
            # Onto an absent or empty folder the rename succeeds; onto a non-empty one it fails.
            os.rename(new, out)
            return
        except OSError as err:
            if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            if not self.force:
                raise OutputExistsError(self.dest, "replace") from None
        if _exchange(new, out):  # now `new` holds the old folder, removed by discard()
            return
        old = _mkdtemp(self.dest)
        os.rename(out, old)  # onto the empty folder just made
        try:
            os.rename(new, out)
        except OSError:
            os.rename(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)

    def discard(self) -> None:
        """Remove the temporary folder (after `commit`: the old folder swapped out); `dest` is untouched."""
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> StagedFolder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        if exc_type is None:
            self.commit()
        else:
            self.discard()


# ---------------------------------------------------------------------------------------------
# One writer at a time
# ---------------------------------------------------------------------------------------------


@contextmanager
def locked(path: StrPath) -> Iterator[None]:
    """Hold an exclusive advisory lock on the existing file or folder `path` (`flock`), or raise
    OutputError at once if another process holds it. Released when the block ends or the process
    dies, so a killed run leaves no stale lock. A file replaced by a rename while we waited is
    locked again under its new identity."""
    while True:
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as err:
            raise OutputError(path, f"cannot open: {err.strerror or err}") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(path, "is being written by another run; wait for it to finish") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        os.close(fd)


__all__ = [
    "PARTIAL_SUFFIX",
    "OutputError",
    "OutputExistsError",
    "StagedFile",
    "StagedFolder",
    "StreamedFile",
    "check_file_output",
    "check_folder_output",
    "distinct_outputs",
    "is_partial",
    "locked",
    "publish",
    "refuse_inputs",
    "write_bytes",
    "write_text",
]
