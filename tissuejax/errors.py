"""Every error class of tissuejax, with one base: :class:`TissuejaxError`.

``except tissuejax.TissuejaxError`` catches any problem tissuejax reports on purpose (bad
input, a failed solve, an unusable file, a haptic fault); each class also derives from the
built-in exception a caller would expect (``ValueError`` for bad input, ``RuntimeError`` for
a failed computation, ``OSError`` for an output that cannot be written), so older
``except ValueError`` code keeps working.  Messages name the problem and the fix.

The classes are defined here and re-exported by the modules that raise them
(``tissuejax.mesh.MeshError``, ``tissuejax.scene.SceneError``, ...).  This module imports
nothing from the package, so any module may import it.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

__all__ = [
    "TissuejaxError",
    "MeshError",
    "LEMError",
    "SceneError",
    "SweepError",
    "ToolError",
    "CollisionError",
    "SolverError",
    "TimeStepError",
    "PrecisionError",
    "ResultsError",
    "OutputError",
    "RecordingError",
    "ModelError",
    "DeviceError",
    "HapticLoopError",
]


class TissuejaxError(Exception):
    """Base of every error tissuejax raises on purpose; the message names the problem and the fix."""


# -- input ---------------------------------------------------------------------------------
class MeshError(TissuejaxError, ValueError):
    """A mesh that cannot be used; the message names the element and the fix."""


class LEMError(MeshError):
    """A surface or setting a long-element body cannot be built from; the message names the fix."""


class SceneError(TissuejaxError, ValueError):
    """A scene that cannot be used (unknown key, wrong type or value, missing node set, a
    time step above the stability bound, ...); the message names the key path and the fix."""


class SweepError(SceneError):
    """A sweep file that cannot be used (unknown key, wrong type or value, a parameter key the
    scene rejects) or a results file that does not belong to the sweep; the message names the
    key path and the fix."""


class ToolError(TissuejaxError, ValueError):
    """A tool, trajectory or contact setting that cannot be used; the message names the fix."""


class CollisionError(TissuejaxError, ValueError):
    """A collision tree, query or buffer that cannot be used (malformed primitives, positions
    of the wrong shape or not finite, a negative distance, a candidate buffer that overflowed);
    the message names the fix."""


class RecordingError(TissuejaxError, ValueError):
    """A recording (HDF5 or CSV) is malformed; the message names the field and the fix."""


class ModelError(TissuejaxError, ValueError):
    """The model cannot describe this recording (wrong protocol, specimen or option)."""


# -- computation ---------------------------------------------------------------------------
class SolverError(TissuejaxError, RuntimeError):
    """A solve failed (diverged, NaN, no convergence after step/load halving).

    Attributes: ``state`` — the last good positions (N,3) (and velocities for dynamics, as a
    dict); ``info`` — the failing solve's diagnostics; ``path`` — where the state was saved, if it
    was."""

    def __init__(self, message: str, state: Any = None, info: Any = None, path: Any = None):
        super().__init__(message)
        self.state = state
        self.info = info
        self.path = path


class TimeStepError(TissuejaxError, ValueError):
    """An explicit time step above the stability bound."""


class PrecisionError(TissuejaxError, RuntimeError):
    """A computation that needs float64 was asked for while JAX runs in float32; the message
    names the fix (:func:`tissuejax.enable_x64`)."""


# -- files ---------------------------------------------------------------------------------
class ResultsError(TissuejaxError, ValueError):
    """A results / state file that cannot be written or read; the message says why."""


class OutputError(TissuejaxError, OSError):
    """An output that cannot be written: a folder that is a file or not writable, a full
    disk, a file-size limit, ...  ``errno`` and ``filename`` as for ``OSError``; ``str()`` is
    the one-line message (path, cause, fix; for a run that failed midway also what was still
    saved).  ``saved``: kind -> path of the files that were written all the same;
    ``summary``: the run's summary dict (``status`` "failed"), when a run got that far."""

    def __init__(self, message: str, *, code: int | None = None, filename: str | os.PathLike | None = None, saved: Mapping[str, str] | None = None, summary: Mapping[str, Any] | None = None) -> None:
        OSError.__init__(self, code, message, None if filename is None else str(filename))
        self.message = message
        self.saved = dict(saved or {})
        self.summary = summary

    def __str__(self) -> str:
        return self.message

    def __reduce__(self):  # picklable across processes, keyword arguments included
        return (_output_error, (self.message, self.errno, self.filename, self.saved, self.summary))


def _output_error(message, code, filename, saved, summary) -> OutputError:
    return OutputError(message, code=code, filename=filename, saved=saved, summary=summary)


# -- haptics -------------------------------------------------------------------------------
class DeviceError(TissuejaxError, RuntimeError):
    """A device cannot be opened or used (missing driver, bad trajectory file, ...)."""


class HapticLoopError(TissuejaxError, RuntimeError):
    """A side of the haptic loop failed; ``thread`` names it ("haptic", "physics" or "physics
    process"), ``__cause__`` is the error when it happened in this process (for the physics
    process the message carries the child's traceback text).  ``fault``: the
    :class:`~tissuejax.haptics.options.Fault`; ``run``: the :class:`~tissuejax.haptics.loop.HapticRun`
    recorded up to the fault (None when the loop never started, e.g. a failed build)."""

    def __init__(self, message: str, thread: str = "", run: Any = None, fault: Any = None):
        super().__init__(message)
        self.thread = thread
        self.run = run
        self.fault = fault
