"""One safe way to write files, for every command.

Every file probeflow-eval writes goes through here, so four promises hold everywhere:

- **No write follows a link.** A target that is a symbolic link is refused; temporary files are created
  exclusively (``O_CREAT | O_EXCL | O_NOFOLLOW``) in the target's own directory, so nobody can plant a link
  under the temporary name either; appends and locks open with ``O_NOFOLLOW``.
- **A reader never sees half a file.** Whole files are written to the temporary file and renamed over the
  target (atomic on POSIX); a failed write removes its temporary file and leaves the old target as it was.
  :func:`write_together` does the same for the files of one output (all written, then all renamed).
- **Short writes are finished or raise.** ``os.write`` may write less than asked (a full disk, a signal);
  :func:`write_all` loops until everything is written and raises ``OSError(ENOSPC)`` when nothing more fits.
- **Outputs are checked before the work** (:func:`check_outputs`): one that would replace an input of the
  same command is refused, an existing one needs ``overwrite``, a parent that cannot be written is named.

Errors a user can cause are :class:`OutputError` (a ``ValueError``: the CLI prints one line, exit 2).
"""

from __future__ import annotations

import errno
import os
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class OutputError(ValueError):
    """An output that must not be written (a link, an input of the same command, an existing file)."""


def refuse_link(path: str | Path) -> Path:
    """``path``, or OutputError when it is a symbolic link (probeflow-eval never writes through one)."""
    path = Path(path)
    if path.is_symlink():
        raise OutputError(
            f"{path} is a symbolic link (to {os.readlink(path)}); probeflow-eval never writes "
            "through links: remove it or pick another path"
        )
    return path


def write_all(fd: int, data: bytes) -> None:
    """Write every byte of ``data`` to ``fd`` (looping over short writes); ENOSPC when nothing more fits."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = view[written:]


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` with ``data`` atomically, through an exclusive temporary file beside it."""
    return write_together({path: data})[0]


def write_together(files: Mapping[str | Path, bytes]) -> list[Path]:
    """Replace several files so that a failure (a full disk mid-way) leaves every one of them as it was.

    Each file is written whole to its own exclusive temporary file beside its target first; only once all
    are written are they renamed into place, in the given order (renames need no space, so a full disk
    cannot stop the second half). So a checkpoint's weights and config, or a report and its figures, never
    end up half old and half new, and a failure leaves no temporary file.
    """
    staged: list[tuple[Path, Path]] = []
    try:
        for path, data in files.items():
            path = refuse_link(path)
            staged.append((_stage(path, data), path))
        for tmp, path in staged:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    return [path for _, path in staged]


def _stage(path: Path, data: bytes) -> Path:
    """``data`` in a new exclusive temporary file beside ``path``; nothing is left behind when that fails."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC, 0o644)
    try:
        try:
            write_all(fd, data)
        finally:
            os.close(fd)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def open_append(path: str | Path) -> int:
    """A file descriptor appending to ``path`` (created if missing); refuses a link."""
    return _open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)


def open_lock(path: str | Path) -> int:
    """A read-write descriptor of ``path`` (created if missing), for ``flock``; refuses a link."""
    return _open(path, os.O_RDWR | os.O_CREAT)


def _open(path: str | Path, flags: int) -> int:
    try:
        return os.open(path, flags | _NOFOLLOW | _CLOEXEC, 0o644)
    except OSError as err:
        if err.errno == errno.ELOOP:
            refuse_link(path)
        raise


def make_dir(path: str | Path) -> Path:
    """``path`` as a directory (with its parents); OutputError when something else is in the way."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"cannot make the directory {path}: a parent of it is a file") from None
    return path


def check_outputs(
    outputs: Iterable[str | Path], *, inputs: Iterable[str | Path] = (), overwrite: bool = False, flag: str = "--out"
) -> None:
    """Refuse, before any work, outputs that are links, inputs of the same command, or (without ``overwrite``)
    already there; and outputs whose directory cannot be written."""
    inputs = [Path(p) for p in inputs]
    for out in map(Path, outputs):
        refuse_link(out)
        for source in inputs:
            if _same(out, source):
                raise OutputError(f"{flag} {out} would replace {source}, which this command reads; pick another path")
        if out.is_dir():
            raise OutputError(f"{flag} {out} is a directory; expected a file path")
        if out.exists() and not overwrite:
            raise OutputError(f"{out} exists; pass --overwrite to replace it, or pick another {flag}")
        _check_writable(out.parent, flag)


def check_output_dir(
    path: str | Path, *, overwrite: bool = False, marker: str | None = None, flag: str = "--out"
) -> None:
    """Refuse an output directory that is a file, unwritable, or (without ``overwrite``) already holds ``marker``
    (the file that says the directory is complete, e.g. a checkpoint's ``config.json``)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path} exists and is not a directory")
    if marker is not None and (path / marker).exists() and not overwrite:
        raise OutputError(f"{path} already holds {marker}; pass --overwrite to replace it, or pick another {flag}")
    if marker is not None:
        refuse_link(path / marker)
    _check_writable(path, flag)


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b) or a.resolve() == b.resolve()
    except OSError:
        return False


def _check_writable(directory: Path, flag: str) -> None:
    """The nearest existing ancestor of ``directory`` must be a writable directory."""
    probe = directory
    while not probe.exists():
        if probe.is_symlink():  # a dangling link in the way
            raise OutputError(f"{flag}: {probe} is a dangling symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{flag}: {probe} is not a directory, so {directory} cannot be made")
    if not os.access(probe, os.W_OK | os.X_OK):
        reason = "a read-only file system" if _read_only(probe) else "no write permission"
        raise OutputError(f"{flag}: cannot write in {probe} ({reason})")


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False
