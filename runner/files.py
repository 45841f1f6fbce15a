"""Writing outputs safely: the one atomic file writer, the one CSV writer, directory locks, staged directories.

Training writes its run directory with these (:mod:`train.trainer`), and so does every study of
:mod:`funnel_arm.experiments`: a file is written to a temporary file in its directory, flushed and moved in
place (:func:`atomic_write`); a directory of outputs is built beside its target and moved in place when it is
complete (:class:`StagedDir`); a directory that a process writes is locked (:class:`DirLock`), so that a
second writer ends at once naming the first. A refused directory is a :class:`~funnel_env.errors.ParamError`
naming the parameter (``out`` of :class:`StagedDir`, ``directory`` of :class:`DirLock`). Standard library and
that error only.
"""

from __future__ import annotations

import csv
import errno
import fnmatch
import json
import os
import re
import shutil
import socket
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from funnel_env.errors import ParamError

__all__ = ["DirLock", "StagedDir", "atomic_write", "lock_path", "replace_dir", "write_csv"]


# -- argument types ----------------------------------------------------------------------------------


# -- locks -----------------------------------------------------------------------------------------------
def lock_path(directory: str | Path) -> Path:
    """The lock file of ``directory``: ``.NAME.lock`` beside it (it survives the directory being replaced)."""
    d = Path(directory).absolute()
    return d.parent / f".{d.name}.lock"


def _describe_holder(text: str) -> str:
    try:
        doc = json.loads(text)
        pid, host = int(doc["pid"]), doc.get("host", "?")
        command, since = doc.get("command", "?"), doc.get("since", "?")
    except (ValueError, TypeError, KeyError):
        return "a process that left no description"
    return f"pid {pid} on {host}, {command}, since {since}"


class DirLock:
    """An exclusive lock on a directory that one process writes: ``fcntl.flock`` on :func:`lock_path`.

    The lock file holds the writer's pid, host, command and start time. The operating system releases a
    ``flock`` when its process ends, however it ends, so a lock can never outlive its writer: a lock file
    left by a killed process is taken over by the next writer (which says so on stderr). A second writer
    while the first runs gets a :class:`~funnel_env.errors.ParamError` of ``directory`` naming the holder's
    pid (the CLI's exit 2). The file is removed when the lock is released. Where ``fcntl`` does not exist
    (Windows) the lock does nothing.

    Parameters
    ----------
    directory : str or Path
        The directory to lock (need not exist; its parent is created).
    note : file or None
        Where the note about a stale lock taken over goes (default ``sys.stderr``).
    wait : bool
        Wait for the holder to release the lock instead of failing (for short critical sections such as a
        read-modify-write of a shared table).

    Raises
    ------
    ValueError
        From :meth:`acquire`: another process holds the lock, or the lock file cannot be created.
    """

    def __init__(self, directory: str | Path, *, note: Any = None, wait: bool = False) -> None:
        self.directory = Path(directory)
        self.path = lock_path(directory)
        self.note = note
        self.wait = wait
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> DirLock:
        """Take the lock (at once or not at all); returns ``self``."""
        if self._fd is not None:
            return self
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            return self
        for anc in (self.path.parent, *self.path.parent.parents):
            if anc.exists():
                if not anc.is_dir():
                    raise ParamError("directory", f"{{param}}: {anc} is a file, not a directory")
                break
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ParamError(
                "directory", f"{{param}}: cannot create {self.path.parent} ({exc.strerror or exc})"
            ) from None
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise ParamError(
                    "directory", f"{{param}}: cannot create the lock file {self.path} ({exc.strerror or exc})"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if self.wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _describe_holder(_read_fd(fd))
                os.close(fd)
                raise ParamError(
                    "directory",
                    f"{{param}}: {self.directory} is locked by another process writing it ({holder}); wait for it "
                    f"to finish or stop it (lock file {self.path})",
                ) from None
            except OSError as exc:  # a filesystem without locks: go on unlocked rather than stop the user
                os.close(fd)
                print(
                    f"note: {self.directory}: cannot be locked ({exc.strerror or exc}); make sure no other process "
                    "writes it",
                    file=self.note or sys.stderr,
                    flush=True,
                )
                return self
            try:  # the holder may have released (and removed) the file between our open and our flock
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = _read_fd(fd)
        me = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join(["funnel-arm", *sys.argv[1:]]) if sys.argv else "funnel-arm",
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(me).encode(), 0)
        except OSError as exc:  # a full disk, a quota
            try:
                os.unlink(self.path)  # ours: we hold its lock
            except OSError:
                pass
            os.close(fd)
            raise ParamError(
                "directory", f"{{param}}: cannot write the lock file {self.path} ({exc.strerror or exc})"
            ) from None
        self._fd = fd
        if old.strip():
            print(
                f"note: {self.directory}: took over the lock left by {_describe_holder(old)}, which no longer runs",
                file=self.note or sys.stderr,
                flush=True,
            )
        return self

    def release(self) -> None:
        """Release the lock and remove its file (a no-op if not held)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.unlink(self.path)
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


def _read_fd(fd: int) -> str:
    try:
        return os.pread(fd, 4096, 0).decode("utf-8", "replace")
    except OSError:  # pragma: no cover
        return ""


# -- output directories ------------------------------------------------------------------------------
class StagedDir:
    """An output directory that is written in a temporary directory beside it and moved into place at the end.

    Created before any work, so that an ``--out`` that is empty, a file, cannot be created or written, holds
    files that the command does not write, or is being written by another process (:class:`DirLock`)
    fails first. :meth:`commit` replaces ``out`` by the complete new directory (the old one is moved aside
    and removed); :meth:`discard` (or leaving a ``with`` block by an exception) removes the temporary
    directory and leaves ``out`` as it was. ``out`` thus always holds either all of the old results or all
    of the new ones. ``out`` is locked from the constructor to :meth:`commit` or :meth:`discard`.

    A symbolic link ``out`` is followed (its target is replaced, the link is kept), and the current directory
    or one above it is refused (its contents cannot be replaced under the process that runs in it). Holding
    the lock, the constructor removes what killed runs left for ``out`` (``.OUT.partial-*``, ``.OUT.old-*``;
    only real directories of this user). A stage that is a symbolic link, belongs to another user, or holds
    an entry that the command does not write is refused.

    Parameters
    ----------
    out : str or Path
        The output directory (need not exist).
    outputs : iterable of str, optional
        Glob patterns of the entries that the command writes; an existing ``out`` holding anything else is
        refused (its contents would be replaced). None: ``out`` must be empty or absent.
    command : str
        The command (for messages).
    resumable : bool
        Stage in ``OUT.partial`` beside ``out`` (not a random name) and keep it, with what it holds, when
        the work fails (:meth:`keep`): a later run of the command finds it again (:attr:`resumed`).
    stage_entries : iterable of str
        Glob patterns of what a resumable stage may hold besides ``outputs`` (e.g. a job cache); kept by
        :meth:`clear`.

    Attributes
    ----------
    out : Path
        The final directory.
    path : Path
        The temporary directory to write into.
    resumed : bool
        ``resumable`` and ``OUT.partial`` was there already.

    Raises
    ------
    ValueError
        If ``out`` is empty, a file, the current directory, holds foreign entries, cannot be written, or is
        locked, or its stage is a link, another user's or holds foreign entries (the message names it).
    """

    def __init__(
        self,
        out: str | Path,
        *,
        outputs: Iterable[str] | None = None,
        command: str = "funnel-arm",
        resumable: bool = False,
        stage_entries: Iterable[str] = (),
    ) -> None:
        if not str(out).strip():
            raise ParamError("out", "{param}: empty; give a directory")
        self.out = _resolve_out(out)
        self.resumed = False
        self._done = False
        self._outputs = tuple(outputs or ())
        self._command = command
        self._stage_entries = tuple(stage_entries)
        if self.out.exists() and not self.out.is_dir():
            raise ParamError("out", f"{{param}}: {self.out} is a file, not a directory")
        parent = self.out.absolute().parent
        for anc in (parent, *parent.parents):
            if anc.exists():
                if not anc.is_dir():
                    raise ParamError("out", f"{{param}}: {anc} is a file, not a directory")
                break
        try:
            self._lock = DirLock(self.out).acquire()
        except ParamError as exc:
            raise exc.renamed("out") from None
        try:
            _sweep_stale(self.out)
            self._check(outputs, command)
            self.path = self._stage(parent, resumable)
        except BaseException:
            self._lock.release()
            raise

    def _check(self, outputs: Iterable[str] | None, command: str) -> None:
        if self.out.is_dir():
            patterns = tuple(outputs or ())
            for entry in sorted(p.name for p in self.out.iterdir()):
                if not any(fnmatch.fnmatch(entry, pat) for pat in patterns):
                    raise ParamError(
                        "out",
                        f"{{param}}: {self.out} holds {entry!r}, which {command} does not write; its contents are "
                        f"replaced, so give a new or empty directory, or one of an earlier {command} run",
                    )
            if not os.access(self.out, os.W_OK | os.X_OK):
                raise ParamError("out", f"{{param}}: {self.out} is not writable")

    def _stage(self, parent: Path, resumable: bool) -> Path:
        try:
            parent.mkdir(parents=True, exist_ok=True)
            if not resumable:
                return Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=parent))
            path = parent / f"{self.out.name}.partial"
            self._check_stage(path)
            self.resumed = path.is_dir()
            path.mkdir(exist_ok=True)
            probe_write(path)
            return path
        except OSError as exc:
            raise ParamError("out", f"{{param}}: cannot create {self.out} ({exc.strerror or exc})") from None

    def _check_stage(self, path: Path) -> None:
        """Refuse a resumable stage that is not a directory of this user holding only what the command writes."""
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        where = f"{path} (where {self.out} is staged)"
        if stat.S_ISLNK(st.st_mode):
            raise ParamError(
                "out", f"{{param}}: {where} is a symbolic link; remove the link (its target is left alone)"
            )
        if not stat.S_ISDIR(st.st_mode):
            raise ParamError("out", f"{{param}}: {where} is a file; move it away")
        if st.st_uid != os.geteuid():
            raise ParamError("out", f"{{param}}: {where} is owned by another user (uid {st.st_uid}); move it away")
        patterns = self._outputs + self._stage_entries
        for entry in sorted(path.iterdir()):
            if entry.is_symlink() or not any(fnmatch.fnmatch(entry.name, pat) for pat in patterns):
                what = "a symbolic link" if entry.is_symlink() else f"not written by {self._command}"
                raise ParamError(
                    "out", f"{{param}}: {where} holds {entry.name!r}, {what}; move it away (or remove {path})"
                )

    def clear(self) -> None:
        """Remove from the stage what the command writes (``outputs``), keeping ``stage_entries`` (a job cache)."""
        for entry in self.path.iterdir():
            if any(fnmatch.fnmatch(entry.name, pat) for pat in self._stage_entries):
                continue
            if not any(fnmatch.fnmatch(entry.name, pat) for pat in self._outputs):
                raise ParamError("out", f"{{param}}: {self.path} holds {entry.name!r}, not written by {self._command}")
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()

    def commit(self) -> Path:
        """Move the complete new directory into place (replacing ``out``); returns ``out``."""
        if self._done:
            return self.out
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self.path, 0o777 & ~umask)  # mkdtemp creates 0700; the results are not private
            old = None
            if self.out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.old-", dir=self.path.parent))
                os.rmdir(old)
                os.rename(self.out, old)
            try:
                os.rename(self.path, self.out)
            except BaseException:
                if old is not None:
                    os.rename(old, self.out)
                raise
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
            self._done = True
        finally:
            if self._done:
                self._lock.release()
        return self.out

    def discard(self) -> None:
        """Remove the temporary directory (``out`` is left as it was)."""
        if not self._done:
            shutil.rmtree(self.path, ignore_errors=True)
            self._done = True
            self._lock.release()

    def keep(self) -> Path:
        """Leave the temporary directory as it is (``out`` is left as it was) and release the lock; returns it."""
        if not self._done:
            self._done = True
            self._lock.release()
        return self.path

    def __enter__(self) -> StagedDir:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def _resolve_out(out: str | Path) -> Path:
    """``out`` as given, or the absolute path of its target if it is a symbolic link; the current directory or one
    above it refused."""
    path = Path(out)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    real, cwd = Path(os.path.realpath(path)), Path(os.path.realpath(os.getcwd()))
    if real == cwd or real in cwd.parents:
        raise ParamError(
            "out",
            f"{{param}}: {out} is the current directory or holds it; its contents are replaced, which cannot be done "
            "under a process that runs in it: give a new directory (e.g. {param} results)",
        )
    return path


_STALE = r"\.{name}\.(partial|old|new)-[a-z0-9_]{{8}}"


def _sweep_stale(out: Path) -> None:
    """Remove the stages that killed writers of ``out`` left (call with ``out``'s lock held).

    Only real directories of this user named as :class:`StagedDir` and :func:`replace_dir` name them
    (``.OUT.partial-XXXXXXXX``, ``.OUT.old-XXXXXXXX``, ``.OUT.new-XXXXXXXX``): every writer holds the lock while
    its stage exists, so one found with the lock held by the caller belongs to no running process.
    """
    pattern = re.compile(_STALE.format(name=re.escape(out.name)))
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return
    for entry in entries:
        if not pattern.fullmatch(entry.name):
            continue
        try:
            st = os.lstat(entry)
        except OSError:
            continue
        if stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid():
            shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap the directories ``a`` and ``b`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where it
    does not exist."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):  # pragma: no cover - an old libc
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL):  # pragma: no cover - a kernel or filesystem without it
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(path: str | Path, build: Callable[[Path], None]) -> None:
    """Build a directory with ``build(tmp)`` beside ``path``, then put it in place of ``path`` whole.

    ``path`` holds either all of the old directory or all of the new one, however the process ends (a kill,
    a full disk while building): the two are exchanged in one step where the system can (Linux), else by two
    renames. What a killed call left (``.NAME.new-*``, ``.NAME.old-*``) is removed by the next call; the
    caller holds a lock on what contains ``path`` (:class:`DirLock`). An ``OSError`` names its file
    (:func:`atomic_write`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_stale(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.new-", dir=path.parent))
    try:
        build(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        if not path.exists():
            os.rename(tmp, path)
            return
        if not _exchange(tmp, path):  # pragma: no cover - not Linux
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.rmdir(old)
            os.rename(path, old)
            os.rename(tmp, path)
            tmp = old
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # name the file where it was to go, not the temporary directory
            name = str(exc.filename) if exc.filename is not None else str(tmp)
            where = str(path) + name[len(str(tmp)) :] if name.startswith(str(tmp)) else name
            if where != exc.filename:
                raise OSError(exc.errno, exc.strerror or str(exc), where) from exc
        raise
    shutil.rmtree(tmp, ignore_errors=True)  # the old directory


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` for a temporary file beside ``path``, then move it to ``path`` (``os.replace``).

    ``write`` gets a path with the same suffix as ``path`` (SB3 appends ``.zip`` otherwise). An ``OSError``
    that names no file (a full disk while writing) is raised again naming ``path``; ``path`` is then left
    as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; saved agents are shared files
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None:
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise


def probe_write(directory: str | Path) -> None:
    """Create and remove a file in ``directory``: an OSError (with its reason) if it cannot be written."""
    fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=directory)
    os.close(fd)
    os.unlink(probe)


def write_json(path: str | Path, doc: Any, indent: int | None = 2) -> None:
    """Write ``doc`` as JSON (values JSON does not know as their ``str``), atomically (:func:`atomic_write`)."""
    text = json.dumps(doc, indent=indent, default=str)

    def write(tmp: Path) -> None:
        tmp.write_text(text)

    atomic_write(Path(path), write)


def write_csv(
    path: str | Path, rows: Iterable[dict[str, Any]], columns: Sequence[str], *, lineterminator: str = "\r\n"
) -> None:
    """Write ``rows`` as a CSV file with exactly ``columns`` (None as an empty cell), atomically.

    The one CSV writer of funnel-arm: every table it writes (evaluations, comparisons, robustness,
    sweeps, aggregates, oracle solutions, tuning trials, training logs) goes through it. Keys outside
    ``columns`` are ignored; the file is written with :func:`atomic_write`, so a reader never sees it half
    written. ``lineterminator`` is the csv module's (its default ``"\r\n"``; the robustness, sweep and
    aggregate tables use ``"\n"``).
    """
    columns = list(columns)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore", lineterminator=lineterminator)
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r[k]) for k in columns})
            fh.flush()
            os.fsync(fh.fileno())

    atomic_write(Path(path), write)
