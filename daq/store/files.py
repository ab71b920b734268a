"""Files written whole or not at all, and never over the station's database.

:func:`write_atomic` is the one way armcal writes a file it produces (an
export, the report's page and plots).  It refuses to write

- over a SQLite database or one of the files SQLite keeps beside one: a file
  that starts with the SQLite or write-ahead-log header, or whose name ends in
  ``-wal``, ``-shm`` or ``-journal`` beside a SQLite database;
- over any of the ``protect`` files (the configured database, compared by
  device and inode, so a symlink or a hard link to it is caught too, and its
  ``-wal``, ``-shm`` and ``-journal`` companions);
- over anything but a regular file (a device node such as ``/dev/full``, a
  FIFO, a socket, a folder);
- through a symbolic link in the last component of the path (a link planted
  where the file will be would redirect the write to a file of the link
  owner's choosing);
- into a folder that users other than its owner may write to, unless the
  folder has the sticky bit (``/tmp``): anyone there could swap the file
  between the check and the rename; or into a folder that belongs to a user
  other than this one, root or the station's service user;
- over a file armcal did not write for that purpose: given the
  :class:`Output` it writes (an export, a report's page or plot, the web
  console's URL file), an existing file is replaced only when its first bytes
  are that output's (never the station's configuration, a lock file, another
  command's output, a file of another program).

A file it replaces keeps its permission bits (a 0600 file stays 0600).
:func:`remove_written` removes a file only while it still is the output
written there.
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from calibrate.errors import InputError
from daq.store.guard import trusted_uids
from daq.store.identity import SQLITE_MAGIC

COMPANIONS = ("", "-wal", "-shm", "-journal")
"""Suffixes of the files SQLite keeps next to a database."""

WAL_MAGICS = (b"\x37\x7f\x06\x82", b"\x37\x7f\x06\x83")
"""The first 4 bytes of a SQLite write-ahead log (either byte order of its checksums)."""


_HEAD_BYTES = 4096


@dataclass(frozen=True)
class Output:
    """What a writer makes, and how a file it made before is told: its first bytes.

    ``what`` names it in a refusal (``a calibration export``); ``pattern``
    is a regular expression over a file's first 4 KiB (bytes) that every file
    of this output matches and a file of another purpose does not.
    """

    what: str
    pattern: bytes

    def made(self, head: bytes) -> bool:
        """Whether a file starting with ``head`` is one of these outputs."""
        return re.match(self.pattern, head, re.DOTALL) is not None


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(_HEAD_BYTES)
    except OSError:
        return b""


def _same_file(a: os.stat_result, b: os.stat_result) -> bool:
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _is_regular(path: str | Path) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def is_sqlite_file(path: str | Path) -> bool:
    """Whether ``path`` (followed through symlinks) is a file starting with the SQLite header."""
    if not _is_regular(path):  # never open a FIFO or a device to look
        return False
    try:
        with open(path, "rb") as fh:
            return fh.read(len(SQLITE_MAGIC)) == SQLITE_MAGIC
    except OSError:
        return False


def sqlite_sidecar_of(path: str | Path) -> Path | None:
    """The database ``path`` belongs to when it is a file SQLite keeps beside one, else None.

    By content (a write-ahead log's header) or by name (``NAME-wal``,
    ``NAME-shm`` or ``NAME-journal`` next to a SQLite database ``NAME``).
    """
    path = Path(path)
    try:
        if not _is_regular(path):
            raise FileNotFoundError(path)
        with open(path, "rb") as fh:
            if fh.read(4) in WAL_MAGICS:
                return path.with_name(path.name.rsplit("-", 1)[0]) if "-" in path.name else path
    except OSError:
        pass
    for suffix in COMPANIONS[1:]:
        if path.name.endswith(suffix) and len(path.name) > len(suffix):
            base = path.with_name(path.name[: -len(suffix)])
            if is_sqlite_file(base):
                return base
    return None


def _folder_problem(folder: Path) -> str | None:
    """Why writing into ``folder`` is unsafe, or None."""
    try:
        st = os.stat(folder)
    except OSError:
        return None  # it does not exist yet: it is made with the process's umask
    if not stat.S_ISDIR(st.st_mode):
        return None
    writable_by_others = st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
    if writable_by_others and not st.st_mode & stat.S_ISVTX and st.st_uid != os.getuid():
        return (f"its folder {folder} may be written by other users (mode {stat.S_IMODE(st.st_mode):04o}, "
                f"owner uid {st.st_uid}) and has no sticky bit, so the file could be swapped under the write")
    if st.st_mode & stat.S_IWOTH and not st.st_mode & stat.S_ISVTX:
        return (f"its folder {folder} may be written by every user (mode {stat.S_IMODE(st.st_mode):04o}) "
                "and has no sticky bit, so the file could be swapped under the write")
    if st.st_uid not in trusted_uids():
        return (f"its folder {folder} belongs to uid {st.st_uid}, not to this user, root or the station's "
                "service user, who may replace or remove the file at any time")
    return None


def check_writable(path: str | Path, protect: Iterable[str | Path] = (), output: Output | None = None) -> None:
    """Refuse a target :func:`write_atomic` must not write (see the module docstring).

    Raises
    ------
    InputError
        ``path`` is (or links to) a SQLite file or one of its companions, a
        protected file, not a regular file, a symbolic link, a file that is
        not an earlier ``output``, or in a folder others may write to or own.
    """
    path = Path(path)
    try:
        target = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        target = None  # nothing there to write over (writing itself says what is wrong)
    except OSError as err:
        raise InputError(f"cannot write {path}: {err.strerror or err}") from err
    for db in protect:
        db = Path(db).expanduser()
        for suffix in COMPANIONS:
            companion = db.with_name(db.name + suffix)
            try:
                theirs = os.stat(companion)
            except OSError:
                theirs = None
            same = target is not None and theirs is not None and _same_file(target, theirs)
            if same or os.path.abspath(path) == os.path.abspath(companion):
                what = "the configured database" if not suffix else f"the configured database's {suffix[1:]} file"
                raise InputError(
                    f"refusing to write over {path}: it is {what} {companion}; choose another file"
                )
    if target is not None and stat.S_ISREG(target.st_mode) and is_sqlite_file(path):
        raise InputError(f"refusing to write over {path}: it is a SQLite database; choose another file")
    try:
        link = os.lstat(path)
    except OSError:
        link = None
    if link is not None and stat.S_ISLNK(link.st_mode):
        raise InputError(f"refusing to write through {path}: it is a symbolic link (to "
                         f"{os.readlink(path)}); give the file itself")
    if target is not None and not stat.S_ISREG(target.st_mode):
        kind = ("a folder" if stat.S_ISDIR(target.st_mode) else "a device" if stat.S_ISCHR(target.st_mode)
                or stat.S_ISBLK(target.st_mode) else "a FIFO" if stat.S_ISFIFO(target.st_mode)
                else "a socket" if stat.S_ISSOCK(target.st_mode) else "not a regular file")
        raise InputError(f"refusing to write over {path}: it is {kind}, not a regular file; choose a file")
    owner = sqlite_sidecar_of(path)
    if owner is not None:
        raise InputError(f"refusing to write over {path}: it is a file SQLite keeps beside the database "
                         f"{owner}; choose another file")
    if output is not None and target is not None and not output.made(_head(path)):
        raise InputError(f"refusing to replace {path}: armcal did not write it as {output.what} (it may be the "
                         "station's configuration, a lock, another command's output or another program's file); "
                         "choose another file, or remove it first")
    problem = _folder_problem(path.parent if str(path.parent) else Path("."))
    if problem:
        raise InputError(f"refusing to write {path}: {problem}; choose a folder only you may write to")


def write_atomic(path: str | Path, data: bytes | str, mode: int = 0o644,
                 protect: Iterable[str | Path] = (), output: Output | None = None) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    A crash or an error leaves the previous file (if any) whole and no
    temporary file behind.  A replaced file keeps its permission bits (and,
    where allowed, its owner and group); a new one gets ``mode``.

    Parameters
    ----------
    path : str or Path
        Where to write (a symbolic link there is refused).
    data : bytes or str
        The content (str is written as UTF-8).
    mode : int
        Permission bits of a new file.
    protect : iterable of path
        Files never to be written over (the configured database).
    output : Output, optional
        What is written: an existing file is replaced only when it is one
        (see the module docstring).  None: only the other checks.

    Returns
    -------
    Path
        ``path`` as given.

    Raises
    ------
    InputError
        When the target is a SQLite database or a protected file, or the
        file cannot be written (with the path and the reason).
    """
    path = Path(path)
    protect = list(protect)
    check_writable(path, protect, output)
    real = path
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", dir=real.parent)
    except OSError as err:
        raise InputError(f"cannot write {path}: {err.strerror or err}") from err
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            old = os.stat(real)
        except FileNotFoundError:
            old = None
        if old is not None and stat.S_ISREG(old.st_mode):
            os.chmod(tmp, stat.S_IMODE(old.st_mode))
            if (old.st_uid, old.st_gid) != (os.getuid(), os.getgid()):
                try:
                    os.chown(tmp, old.st_uid, old.st_gid)
                except PermissionError:
                    pass  # only root may give a file away; the mode is kept all the same
        else:
            os.chmod(tmp, mode)
        check_writable(path, protect, output)  # nothing was swapped in meanwhile
        os.replace(tmp, real)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {err.strerror or err}") from err
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def remove_written(path: str | Path, output: Output) -> bool:
    """Remove ``path`` only while it is still ``output`` (a regular file, no link); True if removed.

    A file put in its place since (the configuration moved there, another
    program's) is left as it is.
    """
    path = Path(path)
    try:
        st = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISREG(st.st_mode) or not output.made(_head(path)):
        return False
    try:
        path.unlink()
    except OSError:
        return False
    return True
