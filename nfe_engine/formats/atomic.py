"""Outputs proven writable before the work, and never half-written after it.

Why: a command that fails -- a full disk, a kill, a bug -- must leave the user's files as they were, and a
command that cannot write its output must say so before minutes of work, not after them.

- `check_output(path)`, before the work: the names fit the filesystem (NAME_MAX, PATH_MAX), the folder
  exists, and a temporary file can be created, written and removed beside the target.
- `atomic_group()` (several outputs: all or none) and `atomic_path()` (one): each output is written to a
  temporary file in its folder; once the block succeeds every temporary file is flushed to disk (fsync)
  and checked (a writer that hit a full disk without saying so leaves it empty), and only then are they
  renamed over the old files. A failure anywhere leaves the old files byte for byte.
- `write_file(path, data)`: what a format made in memory, each write's count checked (a short write is a
  full disk).
- Temporary files are named `.<output name>.nfe-part-<pid>-<random><suffix>` (a digest of the name where
  the name leaves no room): checking or writing an output removes those of its name whose process has
  ended, so a killed command leaves nothing behind for good. `temporary_folder(path)`, for work that
  makes an output (a download), is named so too, ending in `.work`.
- An OSError is an `OutputError` naming the output and saying why (the disk is full, the filesystem is
  read-only, permission denied) and what to do.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ..errors import NFEError, OutputError, shortened

PART = ".nfe-part-"  # in every temporary file's name
_NEARLY_FULL = 1 << 20  # a writer that fails with less free space than this beside it ran out of space
_PROBE = b"\0" * 4096  # one block: a full disk fails the check, not the write after the work

_CLAIMED: dict[str, Path] = {}  # temporary path -> the output it becomes, for errors that name the output

_REASONS = {
    errno.ENOSPC: ("the disk is full", "free some space or write elsewhere"),
    errno.EDQUOT: ("the disk quota is used up", "free some space or write elsewhere"),
    errno.EROFS: ("the filesystem is read-only", "choose a folder you can write to"),
    errno.EACCES: ("permission denied", "choose a folder you can write to"),
    errno.EPERM: ("permission denied", "choose a folder you can write to"),
    errno.ENOENT: ("this folder does not take new files", "choose another folder"),
    errno.ENOTDIR: ("a part of the path is a file, not a folder", "name a folder"),
    errno.ENAMETOOLONG: ("the name is too long for this filesystem", "choose a shorter name"),
}


def output_of(path: str | os.PathLike) -> Path:
    """The output that `path` becomes: itself, or the output a group's temporary path is claimed for."""
    return _CLAIMED.get(str(path), Path(path))


def output_error(path: str | os.PathLike, exc: OSError) -> OutputError:
    """The OSError `exc` met writing `path` (an output, or a claimed temporary of one) as a one-line error."""
    path = output_of(path)
    reason, advice = _REASONS.get(exc.errno, (exc.strerror or str(exc), "check the folder"))
    if exc.strerror and exc.strerror.lower() != reason.lower():
        reason = f"{reason} ({exc.strerror})"
    try:
        kept = f"{path.name} is as it was" if path.exists() else "nothing was written"
    except OSError:
        kept = "nothing was written"
    return OutputError(f"cannot write {shortened(path)}: {reason}; {kept}; {advice}")


def failed_write(path: str | os.PathLike, problem: str) -> OutputError:
    """The error of a writer that failed without an errno (OpenImageIO says "could only write ..."): a full
    disk where the folder has (next to) no space left, else the writer's own words."""
    try:
        stat = os.statvfs(Path(path).parent)
        full = stat.f_bavail * stat.f_frsize < _NEARLY_FULL
    except (OSError, AttributeError):  # AttributeError: no statvfs (Windows)
        full = False
    if full:
        return output_error(path, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
    return OutputError(f"cannot write {shortened(output_of(path))}: {problem}")


def _limits(folder: Path) -> tuple[int, int]:
    """NAME_MAX and PATH_MAX of the filesystem holding `folder` (or its nearest existing ancestor)."""
    for place in (folder, *folder.parents):
        try:
            return os.pathconf(place, "PC_NAME_MAX"), os.pathconf(place, "PC_PATH_MAX")
        except (OSError, ValueError, AttributeError):  # missing, too long, or no pathconf (Windows)
            continue
    return 255, 4096


def _named(path, suffixes: tuple[str, ...] | None, what: str) -> Path:
    """`path` as a Path if a file of that name can be made: a string of names within the filesystem's
    limits, a suffix of `suffixes` where given, in a folder that exists, not a folder itself."""
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise NFEError(f"the {what} must be a file name, got {path!r:.100}")
    if "\0" in str(path):
        raise NFEError(f"the {what} {shortened(repr(str(path)))} holds a NUL character; name a file without one")
    path = Path(path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise NFEError(f"{shortened(path)}: expected a {' or '.join(suffixes)} file name for the {what}")
    full = path.absolute()
    name_max, path_max = _limits(full.parent)
    for part in full.parts:
        if len(os.fsencode(part)) > name_max:
            raise OutputError(
                f"cannot write {shortened(path)}: the name {shortened(part, 40)!r} is {len(os.fsencode(part))} "
                f"bytes long; this filesystem allows at most {name_max}"
            )
    if len(os.fsencode(str(full))) >= path_max:
        raise OutputError(
            f"cannot write {shortened(path)}: the path is {len(os.fsencode(str(full)))} bytes long; "
            f"this filesystem allows at most {path_max - 1}"
        )
    try:
        if not path.parent.is_dir():
            problem = "does not exist" if not path.parent.exists() else "is not a folder"
            raise OutputError(f"cannot write {shortened(path)}: {shortened(path.parent)} {problem}")
        if path.is_dir():
            raise OutputError(f"cannot write {shortened(path)}: it is a folder; name a file")
    except OSError as exc:  # a folder on the way that may not be looked into
        raise output_error(path, exc) from exc
    return path


def _alive(pid: int) -> bool:
    """Whether the process that named a temporary file still runs (then the file is its, not a leftover)."""
    if pid == os.getpid() or os.name == "nt":  # os.kill(pid, 0) would end a process on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        return True
    except (OverflowError, OSError):
        return False
    return True


def _prefix(path: Path, suffix: str) -> str:
    """The start of the names of `path`'s temporaries that end in `suffix` (then pid, '-', random characters,
    `suffix`): `path`'s name, or a digest of it where the name leaves no room."""
    prefix = f".{path.name}{PART}"
    if len(os.fsencode(prefix + suffix)) + 20 > _limits(path.parent)[0]:  # pid, '-', 8 random characters
        prefix = f".{hashlib.sha1(os.fsencode(path.name)).hexdigest()[:16]}{PART}"
    return prefix


def _remove_leftovers(path: Path, prefix: str, suffix: str, remove) -> None:
    """`remove` each of `path`'s temporaries whose process has ended (a killed one's)."""
    leftover = re.compile(re.escape(prefix) + r"(\d+)-[^/]*" + re.escape(suffix) + "$")
    with contextlib.suppress(OSError):
        for name in os.listdir(path.parent):
            found = name.startswith(prefix) and leftover.match(name)
            if found and not _alive(int(found.group(1))):
                with contextlib.suppress(OSError):
                    remove(path.parent / name)


def _temporary(path: Path) -> Path:
    """A new empty temporary file beside `path`, once the ones a killed process left for it are removed."""
    prefix = _prefix(path, path.suffix)
    _remove_leftovers(path, prefix, path.suffix, os.unlink)
    fd, tmp = tempfile.mkstemp(prefix=f"{prefix}{os.getpid()}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


WORK_SUFFIX = ".work"  # a temporary folder's, so that a file's temporaries (the output's suffix) are never taken for it


@contextlib.contextmanager
def temporary_folder(path: str | os.PathLike) -> Iterator[Path]:
    """A new folder beside `path` for the work that makes it (a download, an unpacked archive), removed when
    the block ends. Named as the temporary files are, with `WORK_SUFFIX`: the next one made for `path`
    removes those that killed processes left. `path`'s folder must exist."""
    path = Path(path)
    prefix = _prefix(path, WORK_SUFFIX)
    try:
        _remove_leftovers(path, prefix, WORK_SUFFIX, shutil.rmtree)
        folder = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", suffix=WORK_SUFFIX, dir=path.parent))
    except OSError as exc:
        raise output_error(path, exc) from exc
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _write_all(path: Path, data: bytes) -> None:
    """All of `data` into the file `path`, each write's count checked: a write that takes nothing is a full disk."""
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC | getattr(os, "O_BINARY", 0))
    try:
        view = memoryview(data)
        while view:
            written = os.write(fd, view)
            if written <= 0:
                raise OSError(errno.ENOSPC, "short write", str(path))
            view = view[written:]
    except OSError as exc:
        exc.filename = exc.filename or str(path)
        raise
    finally:
        os.close(fd)


def check_output(path: str | os.PathLike, suffixes: tuple[str, ...] | None = None, what: str = "output") -> Path:
    """`path` as a Path once a file can be written there -- commands call this before their work, not
    after: its names fit the filesystem, its folder exists, it is not a folder, its suffix is one of
    `suffixes` where given, and a temporary file beside it can be created, written and removed."""
    path = _named(path, suffixes, what)
    try:
        probe = _temporary(path)
        try:
            _write_all(probe, _PROBE)
        finally:
            os.unlink(probe)
    except OSError as exc:
        raise output_error(path, exc) from exc
    return path


def _flush(tmp: Path) -> None:
    """The temporary file on disk (fsync) and not empty: none of our formats is, and a writer that met a
    full disk without saying so leaves it so."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)  # where a filesystem that allocates late (ext4, NFS) says it is full
        size = os.fstat(fd).st_size
    except OSError as exc:
        exc.filename = exc.filename or str(tmp)
        raise
    finally:
        os.close(fd)
    if size == 0:
        raise failed_write(tmp, "the writer wrote nothing")


def _sync_folder(folder: Path) -> None:
    """The renames on disk too; filesystems that cannot sync a folder are left to their own ways."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_group() -> Iterator:
    """For outputs that belong together: `tmp = claim(path)` gives a temporary path (see the module) for
    each; when the block fails none is written. When it succeeds all are flushed and checked, then renamed
    into place, the first claimed last (claim the file that refers to the others first)."""
    claimed: dict[Path, tuple[Path, Path]] = {}  # absolute output -> (output, its temporary file)

    def claim(path) -> Path:
        out = _named(path, None, "output")
        if out.absolute() in claimed:
            raise NFEError(f"{shortened(path)} is named for two outputs; give each its own file")
        try:
            tmp = _temporary(out)
        except OSError as exc:
            raise output_error(out, exc) from exc
        claimed[out.absolute()] = (out, tmp)
        _CLAIMED[str(tmp)] = out
        return tmp

    try:
        yield claim
        for _, tmp in claimed.values():
            _flush(tmp)
        umask = os.umask(0)
        os.umask(umask)
        for out, tmp in reversed(claimed.values()):
            # mkstemp makes the file private (and some writers replace it with a private one): outputs get
            # the usual permissions
            os.chmod(tmp, 0o666 & ~umask)
            os.replace(tmp, out)
        for folder in {out.absolute().parent for out, _ in claimed.values()}:
            _sync_folder(folder)
    except OSError as exc:
        ours = [str(tmp) for _, tmp in claimed.values()]
        culprit = ours[-1] if exc.filename is None and ours else exc.filename
        if str(culprit) not in ours:
            raise  # not an output's: an input the block read
        raise output_error(culprit, exc) from exc
    finally:
        for _, tmp in claimed.values():
            _CLAIMED.pop(str(tmp), None)
            with contextlib.suppress(OSError):
                os.unlink(tmp)  # gone already where the block succeeded


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` (same suffix) that becomes `path` if the block succeeds (see
    `atomic_group`); a path that is already a group's temporary is yielded as it is (the group renames it)."""
    if str(path) in _CLAIMED:
        yield Path(path)
        return
    with atomic_group() as claim:
        yield claim(path)


def write_file(path: str | os.PathLike, data: bytes | str) -> None:
    """`data` (str: as UTF-8) into `path` atomically (or into a group's claimed temporary path), each
    write's count checked."""
    with atomic_path(path) as tmp:
        _write_all(tmp, data.encode() if isinstance(data, str) else data)


def folder_path(path, what: str = "output folder") -> Path:
    """`path` as a Path if it can name a folder: a non-empty string without NUL characters."""
    if not isinstance(path, (str, os.PathLike)) or not str(path) or "\0" in str(path):
        raise NFEError(f"the {what} must be a folder's path, got {shortened(repr(path), 100)}")
    return Path(path)


def make_folder(path, what: str = "output folder") -> Path:
    """The folder `path`, made (with its parents) where missing: commands that write into a folder make it
    before their work, so an unwritable place is refused first."""
    path = folder_path(path, what)
    try:
        if path.exists() and not path.is_dir():
            raise OutputError(f"the {what} {shortened(path)} is a file; name a folder")
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(path, exc) from exc
    return path
