"""Atomic file writes and file-system error messages (a leaf module: it imports nothing of
tissuejax, so every writer of the package may use it).

* :func:`atomic_path`: write-to-temporary-then-rename (temporary file + :func:`os.replace`),
  shared by every writer of the package, so an interrupted or failing write never leaves a
  truncated file behind; :func:`temp_path` / :func:`is_temp_of` name and recognise its
  temporary files.
* :func:`describe_os_error`: one line for a file-system failure (path, errno meaning, fix);
  :func:`os_error_text`, :func:`os_errno`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
from pathlib import Path
from typing import Iterator

__all__ = [
    "atomic_path",
    "temp_path",
    "is_temp_of",
    "describe_os_error",
    "os_error_text",
    "os_errno",
]

PathLike = str | os.PathLike


def _tmp_suffix(path: Path) -> str:
    sfx = path.suffixes
    if len(sfx) >= 2 and sfx[-1].lower() in (".gz", ".bz2", ".xz"):
        return "".join(sfx[-2:])
    return path.suffix


def temp_path(path: PathLike) -> Path:
    """A fresh temporary sibling of ``path``: ``.<stem>.tmp-<8 hex digits><ext>`` in the same
    directory (``ext`` the last suffix, or the last two for ``.gz``/``.bz2``/``.xz``), so that
    writers which pick their format from the extension still work."""
    path = Path(path)
    ext = _tmp_suffix(path)
    stem = path.name[: len(path.name) - len(ext)] if ext else path.name
    return path.with_name(f".{stem}.tmp-{secrets.token_hex(4)}{ext}")


def is_temp_of(name: str, final: str) -> bool:
    """True when the file name ``name`` is a temporary of :func:`temp_path` for the final file
    name ``final`` (``.results.tmp-1a2b3c4d.h5`` for ``results.h5``), including temporaries of
    temporaries (``..plot.tmp-1a2b3c4d.tmp-5e6f7a8b.png``, left when a writer that itself writes
    atomically is killed while writing onto a staged temporary)."""
    ext = _tmp_suffix(Path(final))
    stem = final[: len(final) - len(ext)] if ext else final
    return re.fullmatch(r"\.+" + re.escape(stem) + r"(?:\.tmp-[0-9a-f]+)+" + re.escape(ext), name) is not None


# errno -> (meaning, fix) for describe_os_error
_OS_ERRORS: dict[int, tuple[str, str]] = {
    errno.EACCES: ("permission denied", "choose a folder you can write (--out DIR) or change its permissions (chmod u+w)"),
    errno.EPERM: ("operation not permitted", "choose a folder you can write (--out DIR) or change its permissions"),
    errno.EROFS: ("the file system is read-only", "write to another file system (--out DIR)"),
    errno.ENOSPC: ("no space left on the device", "free disk space or write elsewhere (--out DIR); output.every = N, output.positions = false or output.xdmf = false make the outputs smaller"),
    errno.EDQUOT: ("the disk quota is exceeded", "free space within your quota or write elsewhere (--out DIR); output.every = N or output.positions = false make the outputs smaller"),
    errno.EFBIG: (
        "file too large (a file-size limit such as `ulimit -f`, or the file system's largest file)",
        "raise the limit (ulimit -f unlimited) or make the outputs smaller (output.every = N, output.positions = false, output.xdmf = false)",
    ),
    errno.EEXIST: ("a file of that name already exists", "remove or rename it, or choose another path"),
    errno.ENOTDIR: ("a part of the path is a file, not a folder", "give a folder path (--out DIR), or remove the file"),
    errno.EISDIR: ("it is a folder, not a file", "give a file path"),
    errno.ENOENT: ("no such file or folder", "check the path"),
    errno.ENAMETOOLONG: ("the name is too long", "choose a shorter path"),
    errno.EMFILE: ("too many open files", "raise the limit (ulimit -n) or close other programs"),
    errno.EIO: ("input/output error (a failing disk or a lost network file system)", "check the device and write elsewhere (--out DIR)"),
}


def os_errno(err: OSError) -> int | None:
    """The errno of ``err``: ``err.errno``, else the ``errno = N`` of an HDF5 message, else None."""
    if err.errno is not None:
        return int(err.errno)
    m = re.search(r"errno = (\d+)", str(err))  # HDF5's messages: "... errno = 27, error message = 'File too large'"
    return int(m.group(1)) if m else None


def describe_os_error(err: OSError, action: str = "write", path: PathLike | None = None) -> str:
    """One line for a file-system failure: ``cannot <action> <path>: <meaning> [ERRNO]; <fix>``
    (e.g. ``cannot write out/.frames.tmp-1a2b3c4d.h5: file too large (a file-size limit such
    as `ulimit -f`, ...) [EFBIG]; raise the limit ...``).

    The path is ``path``, else ``err.filename``, else the ``filename = '...'`` of an HDF5
    message, else left out; the errno is ``err.errno`` (else the ``errno = N`` of an HDF5 message).  Errnos
    without a known fix give the system's message (``os.strerror``); an error without an
    errno gives its own text."""
    code = os_errno(err)
    path = err.filename if path is None else path
    if path is None:
        m = re.search(r"filename = '([^']*)'", str(err))
        path = m.group(1) if m else None
    meaning, fix = _OS_ERRORS.get(code, (None, None)) if code is not None else (None, None)
    if meaning is None:
        meaning = os.strerror(code) if code is not None else os_error_text(err)
    tag = f" [{errno.errorcode.get(code, str(code))}]" if code is not None else ""
    where = f" {path}" if path is not None and str(path) not in meaning else ""
    return f"cannot {action}{where}: {meaning}{tag}" + (f"; {fix}" if fix else "")


def os_error_text(err: OSError) -> str:
    """``str(err)`` without the ``[Errno N]`` prefix and without a repeated path: the message
    of ``FileNotFoundError(errno.ENOENT, f"mesh file not found: {path}", str(path))`` is
    ``mesh file not found: PATH`` (``str()`` gives ``[Errno 2] mesh file not found: PATH: 'PATH'``)."""
    if err.strerror is None:
        return str(err)
    if err.filename is None or str(err.filename) in err.strerror:
        return err.strerror
    return f"{err.strerror}: {err.filename}"


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Context manager for an atomic file write.

    Yields a temporary path in the same directory as ``path`` (parent directories are
    created), named ``.<stem>.tmp-<random><ext>`` so that writers which pick their format
    from the extension still work.  When the block exits normally the temporary file is
    flushed to disk and renamed onto ``path`` with :func:`os.replace` (atomic on POSIX
    and Windows); when it raises, the temporary file is removed and ``path`` is left
    untouched.  Example::

        with atomic_path("results/run.h5") as tmp:
            with h5py.File(tmp, "w") as f:
                ...
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(errno.ENOENT, "the writer did not create the temporary file", str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
