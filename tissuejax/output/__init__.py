"""Outputs of a simulation run, every one written atomically (SI units throughout).

* :func:`write_xdmf_series` / :class:`XdmfSeriesWriter`: an XDMF 3 time series
  (``NAME.xdmf`` + ``NAME.h5``) of a tetrahedral :class:`~tissuejax.mesh.Mesh` or a
  triangle :class:`~tissuejax.mesh.SurfaceMesh` (the LEM's rendered surface) that ParaView
  opens (use the *XDMF3 Reader T*, the temporal one, or let ParaView pick).  The geometry
  is the **rest** geometry ``X``; every frame stores the displacement ``u = x - X`` [m] as
  point data (plus any other point data, e.g. nodal forces [N]), and (tetra meshes) the
  region tags, plus optional per-cell data, as cell data.  ParaView's *Warp By Vector*
  filter on ``u`` (scale 1) shows the motion.
  meshio's ``TimeSeriesWriter`` writes one geometry shared by all frames and has no API
  for per-frame points, hence displacement rather than deformed points.
* :func:`write_results` / :func:`read_results`: one HDF5 file with everything a run
  produced (schema below).
* :func:`save_state` / :func:`load_state`: a small HDF5 checkpoint of the last good state
  (written when a simulation diverges or is interrupted).
* :func:`plot_series`: a PNG plot of a scene's main output (needs ``tissuejax[plot]``).
* :class:`RunFolder`: the output folder of one run, published as a unit (below);
  :func:`check_output_dir` / :func:`check_output_file`: up-front checks of an output path,
  raising :class:`OutputError` (one line: the path, the cause, the fix).
* :class:`Progress`: a dependency-free progress bar.

Atomicity: every writer writes to temporary files in the destination directory and renames
them into place only once complete (:func:`tissuejax.atomic.atomic_path`); a failure midway
leaves neither a partial file nor a temporary file behind.  The XDMF pair is published
``.h5`` first, then ``.xdmf``, and the ``.xdmf`` always references the final ``.h5`` name.
HDF5 files are written through a Python file object, so a failing write (a full disk, a
file-size limit) raises ``OSError`` with its errno (HDF5's own POSIX driver reports such
failures only while closing, as unraisable errors, and may crash).

Run folders (:class:`RunFolder`): a run writes every file of its folder under a temporary
name (*staging*) and publishes them together in :meth:`RunFolder.commit`: (1) the old run's
entry file (``results.h5``) is removed, then its other files (those of the known run file
names, in reverse publish order, so an index such as ``frames.xdmf`` goes before its data
``frames.h5``; stale files the new run does not produce, e.g. an old ``state.h5``, go too);
(2) the staged files are renamed into place in publish order (``frames.h5`` before
``frames.xdmf``), the entry file last.  So whenever ``results.h5`` exists, every file of the
set beside it is the same run's; an interrupted commit leaves either the old set without
its entry or part of the new set without its entry, which :func:`read_results` refuses
(``FileNotFoundError`` naming the interrupted write).  Every file of a run carries the run's
``run_id`` (uuid4 hex: a root attribute of each HDF5 file, an ``Information`` element of the
``.xdmf``), ``results.h5`` names its companions (root attributes ``frames_file``,
``xdmf_file``, ``state_file``) and :func:`read_results` refuses a companion with another run
id.  A new :class:`RunFolder` removes the temporaries that killed runs left behind.

XDMF file layout: the first frame's grid holds the Topology (tetra or triangle, int64) and
Geometry (float64), the later frames include them with an XInclude pointer (the layout of
FEniCS's ``XDMFFile``).  meshio's own writer keeps the mesh in an extra, static grid outside the
time collection (meshio issue #1399), which VTK's XDMF reader (ParaView's "XDMF Reader")
loads as a second, never-moving block of a multi-block data set; this module moves that
grid into the first frame, so the reader yields one unstructured grid per time step.
Static cell data (region tags, ``cell_data``) are written once and referenced by every frame.

HDF5 results file (``write_results``), ``format_version = 1``.  F = number of frames,
N = nodes, n_tools = tools.  Datasets over 16 KiB are gzip-compressed (level 4, shuffle).

=============================  ==========================  ========  =====================================================
path                           shape / type                unit      meaning
=============================  ==========================  ========  =====================================================
``/`` attr ``format``          str                                   ``"tissuejax-results"``
``/`` attr ``format_version``  int                                   ``1``
``/`` attr ``status``          str                                   ``"completed"``, ``"diverged"``, ``"interrupted"`` or
                                                                     ``"failed"`` (outputs could not be written: disk full, ...)
``/`` attr ``message``         str                                   human-readable outcome (e.g. why it diverged)
``/`` attr ``run_id``          str                                   the run's id (optional; every file of the run has it)
``/`` attr ``<kind>_file``     str                                   a companion file of the same run, by name in this
                                                                     folder (optional): ``frames_file``, ``xdmf_file``, ...
``/`` attr ``created_utc``     str                                   creation time, ISO 8601 UTC (``...+00:00``)
``/`` attr ``n_frames``        int                                   F
``/`` attr ``<pkg>_version``   str                                   ``tissuejax``, ``jax``, ``numpy``, ``h5py``, ``meshio``,
                                                                     ``python`` versions (``"not installed"`` if absent)
``/`` attr ``platform``        str                                   ``platform.platform()``
``/`` attr ``machine``         str                                   ``platform.machine()`` (e.g. ``x86_64``)
``/times``                     (F,) float64                s         time of each frame
``/positions``                 (F, N, 3) float64           m         nodal positions per frame (optional)
``/tools/names``               (n_tools,) str                        tool names (always present, may be empty)
``/tools/forces``              (F, n_tools, 3) float64     N         force each tool feels per frame (optional)
``/tools/positions``           (F, n_tools, 3) float64     m         tool positions per frame (optional)
``/tools/torques``             (F, n_tools, 3) float64     N·m       torque each tool feels about its position per frame
                                                                     (optional; scene runs write it: analytic tools from the
                                                                     reactions on their candidate nodes, mesh tools from the
                                                                     contact forces on their vertices)
``/tools/contact_facets``      (F, n_tools) int64                    surface facets in each tool's contact zones per frame:
                                                                     a facet with a penetrating (g ≤ 0) contact-candidate
                                                                     vertex (optional; scene runs with tools write it)
``/tools/contact_area``        (F, n_tools) float64        m²        area of those facets per frame (optional)
``/tools/contact_zones``       (F, n_tools) int64                    connected contact zones (edge-adjacent facets) per
                                                                     frame (optional)
``/solver/<name>``             (F,) any dtype                        per-frame solver statistics: ``iterations``,
                                                                     ``residual``, ``inner_iterations``, ``converged``, ...
``/outputs/<name>``            (F, ...) any dtype          SI        named per-frame outputs (e.g. ``tip_deflection`` [m])
``/params/<group>/.../<name>`` any shape / str             SI        nested parameter dict, one HDF5 group per level
``/scene``                     str (scalar)                          the scene's TOML text
=============================  ==========================  ========  =====================================================

State checkpoint (``save_state``), ``format_version = 1``: root attributes ``format =
"tissuejax-state"``, ``format_version``, ``t`` [s], ``step``, ``reason``, ``created_utc``,
optional ``run_id`` and the versions above; datasets ``/x`` (N, 3) [m], optional ``/v`` (N, 3) [m/s], group
``/extra`` (nested dict, as ``/params``).
"""

from __future__ import annotations

from ..errors import OutputError, ResultsError
from .folder import RunFolder, check_output_dir, check_output_file
from .hdf5 import FORMAT_VERSION, RESULTS_FORMAT, STATE_FORMAT, provenance_attrs, read_tree, software_versions
from .plots import plot_series
from .progress import Progress
from .results import STATUSES, read_results, write_results
from .state import load_state, save_failure, save_state
from .xdmf import XdmfSeriesWriter, write_xdmf_series

__all__ = [
    "ResultsError",
    "OutputError",
    "RunFolder",
    "save_failure",
    "check_output_dir",
    "check_output_file",
    "RESULTS_FORMAT",
    "STATE_FORMAT",
    "FORMAT_VERSION",
    "STATUSES",
    "software_versions",
    "provenance_attrs",
    "read_tree",
    "write_xdmf_series",
    "XdmfSeriesWriter",
    "write_results",
    "read_results",
    "save_state",
    "load_state",
    "plot_series",
    "Progress",
]
