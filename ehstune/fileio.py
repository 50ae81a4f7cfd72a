"""Atomic, symlink-refusing file writes for every file ehstune puts in a results or export dir.

A file is written to a temporary file in the same directory, flushed to disk and moved over
the target with :func:`os.replace`, so a reader sees the old file or the new one, never a
part. A failed write (disk full, read-only directory, an exception of the writer) removes the
temporary file and leaves the previous file as it was. A target that is a symbolic link, or
whose directory is one, is refused: ehstune never writes through a link to wherever it points.

- :func:`atomic_write_bytes` / :func:`atomic_write_text`: one file from data in memory.
- :func:`atomic_path`: one file from a writer that wants a path (``savefig``, ``to_parquet``);
  the temporary path keeps the target's suffix, so writers that infer the format still work.
- :func:`atomic_files`: several files that appear together (a report): every file is written
  into a private staging directory first and moved into place only when all are written.

The output-path policy, the same for every file any command writes (:func:`check_target`
for every write, :func:`check_output` and :func:`check_output_dir` for the paths a user
gives, checked before any work and again at the write):

- never through a symbolic link at the last component, never into a directory that is one
  (nor create directories inside one);
- never over something that is not a regular file (a directory, FIFO, device, socket), nor
  over a read-only file (the write bits are what counts, also for root);
- never into a results directory (:data:`RESULTS_MARKERS`) or an export directory
  (:data:`EXPORT_MARKER`) unless the writer owns that file (:class:`Owned`), so that
  ``simulate --trace RESULTS/trials.parquet`` is refused instead of replacing the trials;
- never over one of the command's own inputs (``limit --out study.toml``).

A process killed in the middle of a write (SIGKILL, power loss) leaves its temporary file or
staging directory behind; the next write into the same directory removes such leftovers once
they are older than :data:`STALE_AFTER_S` (:func:`sweep_leftovers`), so a concurrent writer's
files in progress are never touched.
"""

from __future__ import annotations

import fnmatch
import os
import re
import secrets
import shutil
import stat
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import EhstuneError


class FileWriteError(EhstuneError):
    """A file cannot be written safely (symlink, not a directory, disk full, read-only).

    ``reason`` is the cause alone (for example the OS message ``No space left on device``).
    """

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason or message


def _os_message(err: OSError) -> str:
    return err.strerror or err.__class__.__name__


def name_part(name: str) -> str:
    """``name`` if it is safe inside a file name (an ASCII identifier), else ValueError."""
    if not (name.isascii() and name.isidentifier()):
        raise ValueError(f"{name!r} is not an ASCII identifier: not usable in a file name")
    return name


#: Files that mark a results directory of ``ehstune tune`` (any one of them; not ``study.db``
#: alone, a name a storage given with ``--storage`` may have in any directory).
RESULTS_MARKERS = ("study.json", "trials.parquet")
#: The file that marks an export directory of ``ehstune export``.
EXPORT_MARKER = "ehstune-export.json"


def directory_kind(d: str | Path) -> str | None:
    """``"results"``, ``"export"`` or None: what ehstune directory ``d`` is."""
    p = Path(d)
    try:
        if (p / EXPORT_MARKER).exists():
            return "export"
        if any((p / m).exists() for m in RESULTS_MARKERS):
            return "results"
    except OSError:
        return None
    return None


@dataclass(frozen=True)
class Owned:
    """Files a writer owns in the directory ``directory`` of kind ``kind`` (``results`` or
    ``export``): the names matching one of ``patterns`` (``fnmatch``, e.g. ``"worst_*.json"``)."""

    directory: Path
    patterns: tuple[str, ...]
    kind: str = "results"

    def covers(self, path: Path, kind: str) -> bool:
        return (
            kind == self.kind
            and _same_dir(path.parent, self.directory)
            and any(fnmatch.fnmatchcase(path.name, pat) for pat in self.patterns)
        )


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):
        return False


def _read_only(st: os.stat_result) -> bool:
    return not st.st_mode & 0o222


def check_target(path: str | Path) -> Path:
    """``path`` as a Path, or FileWriteError if it or its directory is a symlink, it exists
    and is not a writable regular file, or its directory is missing."""
    p = Path(path)
    if p.is_symlink():
        raise FileWriteError(f"{p}: refusing to write through a symbolic link")
    parent = p.parent
    if parent.is_symlink():
        raise FileWriteError(f"{parent}: refusing to write into a symbolically linked directory")
    try:
        st = p.stat()
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise FileWriteError(f"{p}: cannot write: {_os_message(err)}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise FileWriteError(f"{p}: exists and is not a regular file")
    if st is not None and _read_only(st):
        raise FileWriteError(f"{p}: is read-only; not replacing it")
    if not parent.is_dir():
        raise FileWriteError(f"{parent}: no such directory")
    if _read_only(parent.stat()):
        raise FileWriteError(f"{parent}: the directory is read-only; not writing into it")
    return p


def _check_new_dirs(d: Path) -> None:
    """Directories that would be created for ``d`` must not start inside a symlink, a file
    or a results/export directory's file."""
    anc = d
    while not anc.exists() and not anc.is_symlink() and anc != anc.parent:
        anc = anc.parent
    if anc.is_symlink():
        raise FileWriteError(f"{anc}: refusing to write into a symbolically linked directory")
    if anc.exists() and not anc.is_dir():
        raise FileWriteError(f"{anc}: exists and is not a directory")
    if anc.is_dir() and _read_only(anc.stat()):
        raise FileWriteError(f"{anc}: the directory is read-only; not writing into it")


def _foreign(p: Path, owned: Sequence[Owned], what: str) -> None:
    kind = directory_kind(p.parent)
    if kind is None or any(o.covers(p, kind) for o in owned):
        return
    raise FileWriteError(
        f"{p}: is in the {kind} directory {p.parent}, whose files {what} does not own; "
        "write it elsewhere"
    )


def _an_input(p: Path, inputs: Sequence[str | Path]) -> None:
    for i in inputs:
        try:
            if p.exists() and Path(i).exists() and os.path.samefile(p, i):
                raise FileWriteError(f"{p}: is an input of this command; not overwriting it")
        except OSError:
            continue


def check_output(
    path: str | Path,
    owned: Sequence[Owned] = (),
    inputs: Sequence[str | Path] = (),
    what: str = "this command",
) -> Path:
    """``path`` as a Path if a command may write the file there (the policy of this module);
    FileWriteError saying why not otherwise. A missing directory is allowed (the writer
    creates it) unless it would be created inside a symlink or a file."""
    p = Path(path)
    if str(p) in ("", ".") or p.name in ("", ".", ".."):
        raise FileWriteError(f"{str(path)!r}: not a file name")
    if p.parent.exists() or p.parent.is_symlink():
        check_target(p)
    else:
        _check_new_dirs(p.parent)
    _foreign(p, owned, what)
    _an_input(p, inputs)
    return p


def check_output_dir(path: str | Path, own: str | None = None, what: str = "this command") -> Path:
    """``path`` as a Path if a command may create or write into the directory ``path``: not
    a symlink, nor inside one, not a file; not a results or export directory unless it is of
    kind ``own`` ("results" or "export"), and not inside an export directory."""
    d = Path(path)
    if str(d) == "":
        raise FileWriteError("'': not a directory name")
    if d.is_symlink():
        raise FileWriteError(
            f"{d}: is a symbolic link; refusing to write into a directory through it"
        )
    if d.exists() and not d.is_dir():
        raise FileWriteError(f"{d}: exists and is not a directory")
    if d.is_dir() and _read_only(d.stat()):
        raise FileWriteError(f"{d}: the directory is read-only; not writing into it")
    if not d.exists():
        _check_new_dirs(d)
    elif d.parent.is_symlink():
        raise FileWriteError(f"{d.parent}: refusing to write into a symbolically linked directory")
    kind = directory_kind(d) if d.is_dir() else None
    if kind is not None and kind != own:
        article = "an export" if kind == "export" else "a results"
        raise FileWriteError(f"{d}: is {article} directory, which {what} does not write into")
    if directory_kind(d.parent) == "export":
        raise FileWriteError(f"{d}: is inside the export directory {d.parent}")
    return d


def ensure_dir(path: str | Path) -> Path:
    """Create directory ``path`` (and parents) unless it exists; refuse a symlink or a file."""
    p = Path(path)
    if p.is_symlink():
        raise FileWriteError(f"{p}: refusing to write into a symbolically linked directory")
    if p.exists() and not p.is_dir():
        raise FileWriteError(f"{p}: exists and is not a directory")
    if not p.exists():
        _check_new_dirs(p)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise FileWriteError(f"cannot create directory {p}: {_os_message(err)}") from None
    return p


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """Make a rename durable; skipped where directories cannot be opened (not POSIX)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


#: Age [s] after which a leftover temporary file or staging directory is removed.
STALE_AFTER_S = 3600.0
_TEMP_RE = re.compile(r"^\..+\.[0-9a-f]{8}\.tmp(\.[^.]+)?$")
_STAGING_PREFIX = ".ehstune-staging-"


def sweep_leftovers(directory: str | Path, older_than_s: float = STALE_AFTER_S) -> list[Path]:
    """Remove this module's leftovers in ``directory``: temporary files
    (``.<name>.<8 hex>.tmp<suffix>``) and staging directories (``.ehstune-staging-*``) not
    modified for ``older_than_s`` seconds. Symbolic links are never followed or removed.
    Best effort (errors are ignored); returns what was removed."""
    removed: list[Path] = []
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        try:
            if entry.is_symlink():
                continue
            is_temp = entry.is_file() and _TEMP_RE.match(entry.name) is not None
            is_stage = entry.is_dir() and entry.name.startswith(_STAGING_PREFIX)
            if not (is_temp or is_stage):
                continue
            if now - entry.stat(follow_symlinks=False).st_mtime < older_than_s:
                continue
            if is_temp:
                os.unlink(entry.path)
            else:
                shutil.rmtree(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def _new_temp(target: Path) -> Path:
    """Create an empty, new, regular temporary file beside ``target`` (mode per umask)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp{target.suffix}")
        try:
            os.close(os.open(tmp, flags, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileWriteError(f"{target}: cannot create a temporary file beside it")


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError:
        pass  # best effort: the error that got us here is the one to report


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces ``path`` when the block succeeds.

    The temporary file exists (empty) when the block starts and keeps ``path``'s suffix. On
    an exception it is removed and ``path`` is untouched; an OSError becomes FileWriteError.
    """
    target = check_target(path)
    sweep_leftovers(target.parent)
    try:
        tmp = _new_temp(target)
    except OSError as err:
        raise FileWriteError(
            f"cannot write {target}: {_os_message(err)}", _os_message(err)
        ) from None
    try:
        yield tmp
        if tmp.is_symlink() or not tmp.is_file():
            raise FileWriteError(f"{tmp}: the temporary file was replaced during the write")
        _fsync_file(tmp)
        check_target(target)  # still not a symlink at the moment of the move
        os.replace(tmp, target)
    except OSError as err:
        _remove(tmp)
        msg = _os_message(err)
        raise FileWriteError(f"cannot write {target}: {msg}", msg) from None
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(target.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see the module docstring); returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` as UTF-8 to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


class Staging:
    """Files being written into a staging directory, moved into ``directory`` together.

    :meth:`path` gives the staging path of one file (same name as the target, so
    ``path(name).name == name``); :meth:`final` maps a staging path to its target.
    """

    def __init__(self, directory: Path, staging: Path) -> None:
        self.directory = directory
        self.staging = staging
        self.names: list[str] = []

    def path(self, name: str) -> Path:
        """Staging path of the file ``name`` of the target directory (a plain file name)."""
        if not name or name != Path(name).name or name in (".", ".."):
            raise ValueError(f"not a plain file name: {name!r}")
        check_target(self.directory / name)
        if name not in self.names:
            self.names.append(name)
        return self.staging / name

    def write_bytes(self, name: str, data: bytes) -> Path:
        p = self.path(name)
        p.write_bytes(data)
        return p

    def write_text(self, name: str, text: str) -> Path:
        return self.write_bytes(name, text.encode("utf-8"))

    def final(self, staged: Path) -> Path:
        return self.directory / staged.name


@contextmanager
def atomic_files(directory: str | Path) -> Iterator[Staging]:
    """Stage several files and move them into ``directory`` only if the block succeeds.

    ``directory`` is created if missing (and removed again on failure if it is then empty).
    On success every staged file is fsynced and ``os.replace``d onto its target (each move is
    atomic); on failure the staging directory is removed and no target is touched.
    """
    d = Path(directory)
    created = not d.exists() and not d.is_symlink()
    ensure_dir(d)
    sweep_leftovers(d)
    try:
        staging = Path(tempfile.mkdtemp(prefix=_STAGING_PREFIX, dir=d))
    except OSError as err:
        if created:
            _rmdir_quiet(d)
        raise FileWriteError(f"cannot write into {d}: {_os_message(err)}") from None
    stage = Staging(d, staging)
    try:
        yield stage
        for name in stage.names:
            src = staging / name
            if src.is_symlink() or not src.is_file():
                raise FileWriteError(f"{d / name}: was not written")
            _fsync_file(src)
            check_target(d / name)
        for name in stage.names:
            os.replace(staging / name, d / name)
    except OSError as err:
        _cleanup(staging, d, created)
        msg = _os_message(err)
        raise FileWriteError(f"cannot write into {d}: {msg}", msg) from None
    except BaseException:
        _cleanup(staging, d, created)
        raise
    shutil.rmtree(staging, ignore_errors=True)
    _fsync_dir(d)


def _rmdir_quiet(d: Path) -> None:
    try:
        d.rmdir()
    except OSError:
        pass


def _cleanup(staging: Path, d: Path, created: bool) -> None:
    shutil.rmtree(staging, ignore_errors=True)
    if created:
        _rmdir_quiet(d)
