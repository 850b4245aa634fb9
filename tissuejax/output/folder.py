"""Output folders: up-front checks of an output path and :class:`RunFolder`, the files of one run
staged and published as a unit (:mod:`tissuejax.output` docstring, "Run folders")."""

from __future__ import annotations

import contextlib
import errno
import os
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, ContextManager, Iterator, Sequence

from ..errors import OutputError, ResultsError
from ..atomic import describe_os_error, is_temp_of, temp_path

__all__ = ["OutputError", "RunFolder", "check_output_dir", "check_output_file"]

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------------------
# output folders
_PROBE = "tissuejax-probe"  # the probe file of check_output_dir: .tissuejax-probe.tmp-<hex>


def check_output_dir(path: PathLike, what: str = "output folder") -> Path:
    """Check that ``path`` can hold a run's files before any work is done: it is not an
    existing file, it exists or can be created (with its parents), and a file can be
    created and removed in it (a probe ``.tissuejax-probe.tmp-<hex>``).  Returns ``path``;
    raises :class:`OutputError` (``errno`` ENOTDIR for a file where the folder goes, else the
    errno of the failure: EACCES, EROFS, ENOSPC, ...) naming the folder and the fix."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"the {what} {path} is an existing file, not a folder: give a folder path (--out DIR) or move the file away", code=errno.ENOTDIR, filename=path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(describe_os_error(err, f"create the {what}", path), code=err.errno, filename=path) from None
    probe = temp_path(path / _PROBE)
    try:
        with open(probe, "wb") as fh:
            fh.write(b"tissuejax")
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as err:
        raise OutputError(describe_os_error(err, f"write into the {what}", path), code=err.errno, filename=path) from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return path


def check_output_file(path: PathLike, what: str = "output file") -> Path:
    """Check that the file ``path`` can be written (atomically, beside itself): it is not a
    folder and its folder passes :func:`check_output_dir`.  Returns ``path``; raises
    :class:`OutputError` (``errno`` EISDIR for a folder)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"the {what} {path} is a folder: give a file path (e.g. {path / 'results.h5'})", code=errno.EISDIR, filename=path)
    check_output_dir(path.parent, f"folder of the {what} {path.name}")
    return path


class RunFolder:
    """The output folder of one run, published as a unit (:mod:`tissuejax.output` docstring, "Run folders").

    ``RunFolder(path, names, *, entry="results.h5", phase_hook=None, run_id=None)`` checks the
    folder (:func:`check_output_dir`; creates it) and removes the temporaries of ``names``
    that earlier, killed runs left (:attr:`orphans_removed`; in sub-folders too when a name
    has one, e.g. ``"echo/frame.png"``).  ``names``: the file names (relative to ``path``) a
    run of this kind writes, in publish order (e.g. ``frames.h5`` before ``frames.xdmf``);
    ``entry`` the file published last (added to ``names`` when missing): its presence means
    the whole set is this run's.  :attr:`run_id`: ``run_id`` or a fresh uuid4 hex, to be
    stored in every file of the run.

    Writers write through :meth:`stage` (a name) or :meth:`stage_path` (a path in the folder;
    the ``opener`` of :class:`XdmfSeriesWriter`): a temporary path whose file is *staged*
    (fsync-ed and remembered, not renamed) when the block exits normally and removed when
    it raises.  :meth:`commit` publishes the staged files (:mod:`tissuejax.output` docstring): it removes the
    old run's entry file, then every other old file of ``names`` (and of the staged names),
    then renames the staged files in publish order with the entry last.  :meth:`abort`
    removes whatever is staged.  As a context manager it aborts when the block raises.

    ``phase_hook(name)`` is called at every step, so that tests can stop the process at each
    one: ``"prepared"`` (checked and cleaned), ``"staged:<name>"`` (a file staged),
    ``"staged"`` (commit starts), ``"removed:<name>"`` (an old file removed),
    ``"removed-old"``, ``"published:<name>"`` (a file renamed into place), ``"committed"``.
    Runners add their own (:func:`tissuejax.scene.run_scene`: ``"frame:<k>"``).
    """

    def __init__(self, path: PathLike, names: Sequence[str], *, entry: str = "results.h5", phase_hook: Callable[[str], Any] | None = None, run_id: str | None = None) -> None:
        self.path = check_output_dir(path)
        names = [self._check_name(n) for n in names]
        entry = self._check_name(entry)
        self.names: tuple[str, ...] = tuple(dict.fromkeys([n for n in names if n != entry] + [entry]))
        self.entry = entry
        self.run_id = str(run_id) if run_id else uuid.uuid4().hex
        self.phase_hook = phase_hook
        self.committed = False
        self._staged: dict[str, Path] = {}
        self._writing: set[Path] = set()
        self.orphans_removed: list[Path] = self.remove_orphans()
        self.phase("prepared")

    # -- helpers ------------------------------------------------------------------------
    @staticmethod
    def _check_name(name: str) -> str:
        n = Path(name)
        if n.is_absolute() or not n.parts or ".." in n.parts or n.name.startswith("."):
            raise ValueError(f"run file name {name!r} must be a relative path inside the folder, without '..' or a leading dot")
        return n.as_posix()

    def phase(self, name: str) -> None:
        """Report the phase ``name`` to the phase hook (if any)."""
        if self.phase_hook is not None:
            self.phase_hook(name)

    def remove_orphans(self) -> list[Path]:
        """Remove the temporary files of the known names (and of the folder probe) that killed
        runs left behind; returns the paths removed."""
        removed = []
        by_dir: dict[Path, set[str]] = {}
        for n in self.names + (_PROBE,):
            by_dir.setdefault((self.path / n).parent, set()).add(Path(n).name)
        for d, finals in by_dir.items():
            try:
                entries = list(d.iterdir())
            except OSError:
                continue
            for p in entries:
                if p.name.startswith(".") and any(is_temp_of(p.name, f) for f in finals) and p.is_file():
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                        removed.append(p)
        return removed

    @property
    def staged(self) -> dict[str, Path]:
        """name -> temporary path of the files staged so far."""
        return dict(self._staged)

    def final(self, name: str) -> Path:
        """The published path of ``name``."""
        return self.path / self._check_name(name)

    # -- staging -------------------------------------------------------------------------
    @contextlib.contextmanager
    def stage(self, name: str, *, required: bool = True) -> Iterator[Path]:
        """Yield a temporary path for the run file ``name`` (same folder, same extension); when
        the block exits normally the file is fsync-ed and staged for :meth:`commit` (a file
        staged earlier under ``name`` is dropped); when it raises, the temporary is removed.
        ``required=False``: a block that creates no file stages nothing (else
        ``FileNotFoundError``)."""
        name = self._check_name(name)
        tmp = temp_path(self.path / name)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        self._writing.add(tmp)
        try:
            yield tmp
            if not tmp.is_file():
                if not required:
                    return
                raise FileNotFoundError(errno.ENOENT, f"the writer of {name} did not create its temporary file", str(tmp))
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        finally:
            self._writing.discard(tmp)
        old = self._staged.pop(name, None)
        if old is not None:
            with contextlib.suppress(OSError):
                old.unlink()
        self._staged[name] = tmp
        self.phase(f"staged:{name}")

    def stage_path(self, path: PathLike) -> ContextManager[Path]:
        """:meth:`stage` for a path inside the folder (``folder.path / name``), e.g. the
        ``opener`` of :class:`XdmfSeriesWriter`."""
        rel = os.path.relpath(os.path.abspath(path), os.path.abspath(self.path))
        if rel.startswith(".."):
            raise ValueError(f"{path} is not inside the run folder {self.path}")
        return self.stage(rel)

    def discard(self, name: str) -> None:
        """Drop the staged file ``name`` (no-op when none is staged)."""
        tmp = self._staged.pop(self._check_name(name), None)
        if tmp is not None:
            with contextlib.suppress(OSError):
                tmp.unlink()

    def abort(self) -> None:
        """Remove every staged file; the folder keeps the previous run's files (idempotent)."""
        for name in list(self._staged):
            self.discard(name)

    # -- publishing ----------------------------------------------------------------------
    def publish_order(self) -> list[str]:
        """The staged names in the order :meth:`commit` renames them: ``names`` order, staged
        names not in ``names`` after them, the entry last."""
        known = [n for n in self.names if n in self._staged and n != self.entry]
        extra = [n for n in self._staged if n not in self.names]
        return known + extra + ([self.entry] if self.entry in self._staged else [])

    def commit(self) -> dict[str, Path]:
        """Publish the staged files as the folder's run (:mod:`tissuejax.output` docstring); returns name ->
        published path.  ``OSError`` from a removal or a rename propagates (the folder is then
        left in one of the interrupted states, all refused by :func:`read_results`)."""
        if self._writing:
            raise ResultsError(f"cannot commit {self.path}: {', '.join(p.name for p in sorted(self._writing))} still being written")
        self.phase("staged")
        order = self.publish_order()
        old = [self.entry] + [n for n in reversed(self.names) if n != self.entry] + [n for n in order if n not in self.names]
        for name in dict.fromkeys(old):
            p = self.path / name
            if p.is_file() or p.is_symlink():
                p.unlink()
                self.phase(f"removed:{name}")
        self._sync_dirs()
        self.phase("removed-old")
        published = {}
        for name in order:
            dst = self.path / name
            os.replace(self._staged[name], dst)
            del self._staged[name]
            published[name] = dst
            self.phase(f"published:{name}")
        self._sync_dirs()
        self.committed = True
        self.phase("committed")
        return published

    def _sync_dirs(self) -> None:
        """fsync the folder (and sub-folders of names) so the renames are durable (POSIX)."""
        for d in dict.fromkeys((self.path / n).parent for n in self.names):
            with contextlib.suppress(OSError, AttributeError):
                fd = os.open(d, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.abort()
