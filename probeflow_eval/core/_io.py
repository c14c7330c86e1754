"""One safe way to write files, for every command.

Every file probeflow-eval writes goes through here, so four promises hold everywhere:

- **No write follows a link, at any depth below the output.** An output has a root: the directory the user
  named with ``--out`` (a run, a dataset, a checkpoint, a recommendation), or for a file the user named (a
  report, its figures beside it) that file's directory. The root's ancestors are the user's own path, taken as
  they are; a root directory the command owns may not itself be a link (:func:`check_output_dir`); below it,
  every directory (``chunks/<task>/``, ``videos/``, ``confirm/screened/``) is made and entered one component at
  a time without following a link, on a descriptor walked down from the root (``O_NOFOLLOW``; every writer
  takes the ``root``, by default the file's own directory), and the file itself may not be a link. A link
  found anywhere there is an :class:`OutputError` naming it and its target, raised before anything is written
  into it; nothing already written is removed or replaced. Temporary files are created exclusively
  (``O_CREAT | O_EXCL | O_NOFOLLOW``) in the target's own directory, so nobody can plant a link under the
  temporary name either; appends and locks open with ``O_NOFOLLOW`` too.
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
import stat
from collections.abc import Iterable, Mapping
from pathlib import Path

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class OutputError(ValueError):
    """An output that must not be written (a link, an input of the same command, an existing file)."""


def plain_name(text: str) -> str:
    """``text`` in plain file-name characters (``euler:n=10`` -> ``euler-n-10``): video and eval_info names."""
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.") or "x"


def refuse_link(path: str | Path) -> Path:
    """``path``, or OutputError when it is a symbolic link (probeflow-eval never writes through one)."""
    path = Path(path)
    if path.is_symlink():
        raise _link_error(path)
    return path


def write_all(fd: int, data: bytes) -> None:
    """Write every byte of ``data`` to ``fd`` (looping over short writes); ENOSPC when nothing more fits."""
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = view[written:]


def write_bytes(path: str | Path, data: bytes, *, root: str | Path | None = None) -> Path:
    """Replace ``path`` with ``data`` atomically, through an exclusive temporary file beside it."""
    return write_together({path: data}, root=root)[0]


def write_together(files: Mapping[str | Path, bytes], *, root: str | Path | None = None) -> list[Path]:
    """Replace several files so that a failure (a full disk mid-way) leaves every one of them as it was.

    Each file is written whole to its own exclusive temporary file beside its target first; only once all
    are written are they renamed into place, in the given order (renames need no space, so a full disk
    cannot stop the second half). So a checkpoint's weights and config, or a report and its figures, never
    end up half old and half new, and a failure leaves no temporary file. ``root``: the output the files
    belong to (default: each file's own directory); no directory below it, and no target, may be a link.
    """
    staged: list[tuple[int, str, str, Path]] = []  # (directory descriptor, temporary name, name, path)
    try:
        for path, data in files.items():
            path = Path(path)
            directory = _open_dir(path.parent, path.parent if root is None else Path(root))
            try:
                _refuse_link_in(directory, path)
                tmp = _stage(directory, path, data)
            except BaseException:
                os.close(directory)
                raise
            staged.append((directory, tmp, path.name, path))
        for directory, tmp, name, _ in staged:
            os.replace(tmp, name, src_dir_fd=directory, dst_dir_fd=directory)
    except BaseException:
        for directory, tmp, _, _ in staged:
            _unlink(directory, tmp)
        raise
    finally:
        for directory, *_ in staged:
            os.close(directory)
    return [path for *_, path in staged]


def _stage(directory: int, path: Path, data: bytes) -> str:
    """``data`` in a new exclusive temporary file beside ``path``; nothing is left behind when that fails."""
    tmp = f".{path.name}.{secrets.token_hex(4)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC, 0o644, dir_fd=directory)
    except OSError as err:  # name the whole path, not the bare name relative to the descriptor
        raise OSError(err.errno, err.strerror, str(path.with_name(tmp))) from None
    try:
        try:
            write_all(fd, data)
        finally:
            os.close(fd)
    except BaseException:
        _unlink(directory, tmp)
        raise
    return tmp


def _unlink(directory: int, name: str) -> None:
    try:
        os.unlink(name, dir_fd=directory)
    except FileNotFoundError:
        pass


def write_text(path: str | Path, text: str, *, root: str | Path | None = None) -> Path:
    return write_bytes(path, text.encode(), root=root)


def open_append(path: str | Path, *, root: str | Path | None = None) -> int:
    """A file descriptor appending to ``path`` (created if missing); refuses a link (at any depth below ``root``,
    by default the file's directory)."""
    return _open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, root)


def open_lock(path: str | Path, *, root: str | Path | None = None) -> int:
    """A read-write descriptor of ``path`` (created if missing), for ``flock``; refuses a link (as
    :func:`open_append`)."""
    return _open(path, os.O_RDWR | os.O_CREAT, root)


def _open(path: str | Path, flags: int, root: str | Path | None) -> int:
    path = Path(path)
    directory = _open_dir(path.parent, path.parent if root is None else Path(root))
    try:
        return os.open(path.name, flags | _NOFOLLOW | _CLOEXEC, 0o644, dir_fd=directory)
    except OSError as err:
        if err.errno == errno.ELOOP:
            _refuse_link_in(directory, path)
        raise OSError(err.errno, err.strerror, str(path)) from None
    finally:
        os.close(directory)


def make_dir(path: str | Path, *, root: str | Path | None = None) -> Path:
    """``path`` as a directory (with its parents); OutputError when something else is in the way.

    ``root``: the output ``path`` belongs to (``path`` itself, the default, or an ancestor of it). The root and
    its ancestors are made as needed and taken as they are (the user's own path); every directory below the
    root is made and entered without following a link, and a link there is an OutputError naming it.
    """
    path = Path(path)
    os.close(_open_dir(path, path if root is None else Path(root), create=True))
    return path


def check_dir(path: str | Path, *, root: str | Path) -> None:
    """What :func:`make_dir` would refuse, found before the work and without making anything: a link (or a
    file) at a component of ``path`` below ``root`` that already exists. What is missing is left to the
    writer, which makes it without following links."""
    path, root = Path(path), Path(root)
    here = root
    for part in _below(path, root):
        here = here / part
        if here.is_symlink():
            raise _link_error(here)
        if not here.exists():
            return
        if not here.is_dir():
            raise OutputError(f"{here} exists and is not a directory")


def _open_dir(path: Path, root: Path, create: bool = False) -> int:
    """A descriptor of the directory ``path``, reached from ``root`` one component at a time, never through a
    link (each made first when ``create``); the root itself is made (with its parents) or opened as it is."""
    parts = _below(path, root)
    if create:
        _make_root(root)
    fd = os.open(root, _DIRECTORY)
    here = root
    try:
        for part in parts:
            here = here / part
            if create:
                try:
                    os.mkdir(part, 0o777, dir_fd=fd)
                except FileExistsError:
                    pass
            try:
                below = os.open(part, _DIRECTORY | _NOFOLLOW, dir_fd=fd)
            except OSError as err:
                if err.errno not in (errno.ENOTDIR, errno.ELOOP):
                    raise OSError(err.errno, err.strerror, str(here)) from None
                _refuse_link_in(fd, here)
                raise OutputError(f"cannot make the directory {path}: {here} is a file") from None
            os.close(fd)
            fd = below
    except BaseException:
        os.close(fd)
        raise
    return fd


_DIRECTORY = getattr(os, "O_PATH", os.O_RDONLY) | os.O_DIRECTORY | _CLOEXEC


def _make_root(root: Path) -> None:
    if root.exists() and not root.is_dir():
        raise OutputError(f"{root} exists and is not a directory")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"cannot make the directory {root}: a parent of it is a file") from None


def _below(path: Path, root: Path) -> tuple[str, ...]:
    """The components of ``path`` below ``root`` (a programming error when ``path`` is not inside it)."""
    parts = path.relative_to(root).parts
    if ".." in parts:
        raise ValueError(f"{path} climbs out of {root}")
    return parts


def _refuse_link_in(directory: int, path: Path) -> None:
    """OutputError when ``path``'s last component, in the open ``directory``, is a symbolic link."""
    try:
        is_link = stat.S_ISLNK(os.stat(path.name, dir_fd=directory, follow_symlinks=False).st_mode)
    except FileNotFoundError:
        return
    if is_link:
        raise _link_error(path, os.readlink(path.name, dir_fd=directory))


def _link_error(path: Path, target: str | None = None) -> OutputError:
    target = os.readlink(path) if target is None else target
    return OutputError(
        f"{path} is a symbolic link (to {target}); probeflow-eval never writes "
        "through links: remove it or pick another path"
    )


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
    """Refuse an output directory that is a link, a file, unwritable, or (without ``overwrite``) already holds
    ``marker`` (the file that says the directory is complete, e.g. a checkpoint's ``config.json``)."""
    path = refuse_link(path)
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
