"""Mesh import and export through meshio (all coordinates in SI metres).

* :func:`read_mesh` / :func:`write_mesh`: tetrahedral volume meshes with region tags
  (Gmsh 2.2 / 4.1 ``.msh``, ``.vtu``, legacy ``.vtk``, Medit ``.mesh``/``.meshb``,
  Abaqus ``.inp``, XDMF ``.xdmf``/``.xmf`` and the other volume formats meshio knows).
  Linear hexahedra are split into six tetrahedra (Kuhn split, as the generators of
  :mod:`tissuejax.mesh.generators` do).
* :func:`read_surface` / :func:`write_surface`: triangle surfaces (OBJ, STL ascii/binary,
  PLY, OFF, and triangles in ``.vtk``/``.vtu``/``.msh``).
* Writers go through :func:`tissuejax.atomic.atomic_path` (write-to-temporary-then-rename).

Region tags are stored per format so they survive a round trip: ``gmsh:physical`` (=
tag + 1) with ``$PhysicalNames`` in Gmsh 2.2, an ``$ElementData`` view ``region`` (= tag +
1) with ``$PhysicalNames`` in Gmsh 4.1 (meshio writes 4.1 physical groups only per
cell block), ``medit:ref`` in Medit, one ``*ELSET`` per region in Abaqus, cell data
``region`` elsewhere.  Region *names* survive in Gmsh and Abaqus files only; pass
``region_names=`` to :func:`read_mesh` for the others.
"""

from __future__ import annotations

import errno
import os
import re
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import meshio
import numpy as np

from ..atomic import atomic_path
from .core import KUHN_TETS, Mesh, MeshError, SurfaceMesh, boundary_faces, tet_signed_volumes

__all__ = [
    "REGION_KEYS",
    "read_mesh",
    "write_mesh",
    "read_surface",
    "write_surface",
    "mesh_to_meshio",
    "mesh_from_meshio",
]

PathLike = str | os.PathLike

REGION_KEYS: tuple[str, ...] = ("gmsh:physical", "medit:ref", "region", "cell_tags", "CellEntityIds")
"""Cell-data keys searched, in order, for per-tetrahedron region tags."""

_VOLUME_HELP = ".msh (Gmsh 2.2 / 4.1), .vtu, .vtk (legacy VTK), .mesh/.meshb (Medit), .inp (Abaqus), .xdmf/.xmf (XDMF)"
_SURFACE_HELP = ".obj, .stl (ascii or binary), .ply, .off, and triangles in .vtk/.vtu/.msh"
_SURFACE_TYPES = ("triangle", "quad", "polygon")
# meshio's .msh readers are tried Gmsh first (meshio tries ANSYS first)
_EXT_PREFERENCE = {".msh": ["gmsh", "ansys"]}
# meshio writer chosen for an extension, where meshio's own default is not ours
_WRITE_DEFAULT = {".msh": "gmsh22"}
# keyword arguments per writer: Gmsh ascii (portable, exact with %.16e), XDMF with inline
# XML data (the HDF5 variant writes a side file named after the temporary file), VTU
# binary (the ascii VTU writer rounds coordinates to 12 digits)
_WRITE_KWARGS: dict[str, dict[str, Any]] = {
    "gmsh22": {"binary": False},
    "gmsh": {"binary": False},
    "xdmf": {"data_format": "XML"},
    "vtu": {"binary": True},
}
_MULTI_FILE_FORMATS = ("tetgen",)

# VTK/meshio hexahedron order (0-3 bottom counter-clockwise, 4-7 top) -> corner-bit order
# (x, y, z) = 000, 100, 010, 110, 001, 101, 011, 111 used by KUHN_TETS.
_VTK_HEX_TO_BITS = np.array([0, 1, 3, 2, 4, 5, 7, 6])
_HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
_CUBE = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float)


def _positive_kuhn() -> np.ndarray:
    """KUHN_TETS with the odd-permutation tetrahedra flipped, so that all six tetrahedra
    of a right-handed hexahedron are positively oriented."""
    tets = KUHN_TETS.copy()
    neg = tet_signed_volumes(_CUBE, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets


_KUHN_POSITIVE = _positive_kuhn()


# ----------------------------------------------------------------------------------------
# format detection and reading
def _known_extensions() -> list[str]:
    return sorted(meshio.extension_to_filetypes)


def _formats_from_extension(path: Path) -> list[str]:
    """meshio format names for a path, longest matching (compound) extension first."""
    out: list[str] = []
    ext = ""
    for suffix in reversed(path.suffixes):
        ext = (suffix + ext).lower()
        names = _EXT_PREFERENCE.get(ext) or meshio.extension_to_filetypes.get(ext, [])
        out = list(names) + [n for n in out if n not in names]
    return out


def _unknown_extension(path: Path, what: str, help_text: str) -> MeshError:
    return MeshError(
        f"cannot {what} {path}: unknown mesh file extension {path.suffix or '(none)'!r}; "
        f"supported: {help_text}; meshio also knows {', '.join(_known_extensions())}. "
        "Rename the file with the right extension or pass file_format="
    )


def _call_reader(path: Path, fmt: str) -> meshio.Mesh:
    readers = getattr(getattr(meshio, "_helpers", None), "reader_map", None)
    if readers is None:  # pragma: no cover - other meshio layouts
        return meshio.read(path, file_format=fmt)
    if fmt not in readers:
        raise MeshError(f"unknown mesh file format {fmt!r}; meshio reads {sorted(readers)}")
    return readers[fmt](str(path))


def _read_meshio(path: PathLike, file_format: str | None, what: str, help_text: str) -> tuple[meshio.Mesh, Path]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, f"mesh file not found: {path}", str(path))
    if path.is_dir():
        raise MeshError(f"{path} is a directory; give the path of a mesh file ({help_text})")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: the file is empty (0 bytes); re-export the mesh")
    fmts = [file_format] if file_format else _formats_from_extension(path)
    if not fmts:
        raise _unknown_extension(path, what, help_text)
    errors = []
    for fmt in fmts:
        try:
            with warnings.catch_warnings():
                # meshio's STL reader tests the binary size formula on ascii files too
                warnings.filterwarnings("ignore", "overflow encountered", RuntimeWarning)
                return _call_reader(path, fmt), path
        except MeshError:
            raise
        except (Exception, SystemExit) as err:  # meshio readers raise anything, even sys.exit
            errors.append(f"as {fmt}: {type(err).__name__}: {err}")
    raise MeshError(
        f"could not read {path} ({'; '.join(errors)}); the file is corrupt, truncated, holds an "
        f"empty mesh or is not in the format its extension says: re-export it, or pass file_format= (supported: {help_text})"
    )


def _check_points(points: np.ndarray, source: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim == 2 and points.shape[1] == 2:
        raise MeshError(f"{source}: the points are 2-D ({points.shape[0]}, 2); tissuejax needs a 3-D mesh with (x, y, z) coordinates in metres: mesh the geometry as a 3-D volume (e.g. gmsh -3)")
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"{source}: point array has shape {points.shape}; expected (N, 3) coordinates in metres")
    return np.ascontiguousarray(points, dtype=np.float64)


def _cell_dim(block: meshio.CellBlock) -> int | None:
    try:
        return int(block.dim)
    except (AttributeError, KeyError, TypeError):  # pragma: no cover - custom cell types
        return None


def _describe(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{t}: {n} cells" for t, n in counts.items())


def _as_tags(arr: Any, n: int, key: str, source: str, strict: bool) -> np.ndarray | None:
    a = np.asarray(arr)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1 or a.shape[0] != n or not np.issubdtype(a.dtype, np.number):
        if strict:
            raise MeshError(f"{source}: cell data {key!r} has shape {a.shape}, not one number per cell ({n}); pass region_key= naming an integer tag array")
        return None
    if not np.issubdtype(a.dtype, np.integer):
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise MeshError(f"{source}: cell data {key!r} holds non-integer values; pass region_key= naming an integer tag array")
    return a.astype(np.int64)


def _region_tags(m: meshio.Mesh, vol: list[int], region_key: str | None, source: str) -> tuple[list[np.ndarray], dict[int, str]] | None:
    """Per-block tag arrays of the volume blocks and names from the file, or None."""
    sizes = [len(m.cells[i].data) for i in vol]
    if region_key is not None and region_key not in m.cell_data:
        raise MeshError(f"{source}: no cell data {region_key!r}; the file has {sorted(m.cell_data) or 'no cell data'}")
    for key in [region_key] if region_key is not None else REGION_KEYS:
        if key not in m.cell_data:
            continue
        arrays = m.cell_data[key]
        if len(arrays) != len(m.cells):
            if region_key is not None:
                raise MeshError(f"{source}: cell data {key!r} does not cover every cell block")
            continue
        tags = [_as_tags(arrays[i], n, key, source, region_key is not None) for i, n in zip(vol, sizes)]
        if any(t is None for t in tags):
            continue
        names = {}
        for name, value in m.field_data.items():  # Gmsh $PhysicalNames: name -> [tag, dim]
            v = np.asarray(value).ravel()
            if v.size == 2 and np.issubdtype(v.dtype, np.integer) and int(v[1]) == 3:
                names.setdefault(int(v[0]), str(name))
        return tags, names
    # Abaqus *ELSET and similar named cell sets, used when they partition the volume cells
    sets = [(name, s) for name, s in m.cell_sets.items() if not str(name).startswith("gmsh:")]
    if sets:
        tags = [np.full(n, -1, dtype=np.int64) for n in sizes]
        for k, (_, per_block) in enumerate(sets):
            for t, i in zip(tags, vol):
                if i >= len(per_block) or per_block[i] is None:
                    continue
                idx = np.asarray(per_block[i], dtype=np.int64).ravel()
                if idx.size and (idx.min() < 0 or idx.max() >= t.size or np.any(t[idx] >= 0)):
                    return None  # overlapping sets: not a partition into regions
                t[idx] = k
        if all(np.all(t >= 0) for t in tags):
            return tags, {k: str(name) for k, (name, _) in enumerate(sets)}
    return None


def _split_hexahedra(hexes: np.ndarray, source: str) -> np.ndarray:
    """(H, 8) VTK-ordered hexahedra -> (6H, 4) Kuhn tetrahedra (hexahedron h gives tets
    6h..6h+5), positively oriented for right-handed hexahedra."""
    srt = np.sort(hexes, axis=1)
    rep = np.nonzero(np.any(srt[:, 1:] == srt[:, :-1], axis=1))[0]
    if rep.size:
        h = int(rep[0])
        raise MeshError(
            f"{source}: hexahedron {h} repeats a node {hexes[h].tolist()} (a collapsed hexahedron, "
            f"e.g. a wedge stored as a hexahedron; {rep.size} such): convert the mesh to linear "
            "tetrahedra with a mesher (gmsh -3, TetGen)"
        )
    corners = hexes[:, _VTK_HEX_TO_BITS]
    tets = corners[:, _KUHN_POSITIVE].reshape(-1, 4)
    # conformity: every interior quad must get the same diagonal from both hexahedra
    quads = np.sort(hexes[:, _HEX_FACES].reshape(-1, 4), axis=1)
    _, qcount = np.unique(quads, axis=0, return_counts=True)
    n_boundary_quads = int(np.count_nonzero(qcount == 1))
    n_boundary_tris = boundary_faces(tets).shape[0]
    if n_boundary_tris != 2 * n_boundary_quads:
        raise MeshError(
            f"{source}: the hexahedra are not consistently ordered, so the Kuhn split gives "
            f"non-matching diagonals on {(n_boundary_tris - 2 * n_boundary_quads) // 4} shared faces "
            "(a non-conforming tetrahedral mesh); convert the mesh to tetrahedra with a mesher "
            "(gmsh -3, TetGen) or renumber the hexahedra consistently"
        )
    return tets


def _lower_dim_node_sets(m: meshio.Mesh) -> dict[str, np.ndarray]:
    """Node sets from point sets (Abaqus *NSET) and named lower-dimensional Gmsh physical
    groups (e.g. a physical surface ``clamp``)."""
    sets: dict[str, list[np.ndarray]] = {}
    for name, ids in m.point_sets.items():
        sets.setdefault(str(name), []).append(np.asarray(ids, dtype=np.int64).ravel())
    phys = m.cell_data.get("gmsh:physical")
    if phys is not None and len(phys) == len(m.cells):
        for name, value in m.field_data.items():
            v = np.asarray(value).ravel()
            if v.size != 2 or not np.issubdtype(v.dtype, np.integer) or int(v[1]) >= 3:
                continue
            for block, tags in zip(m.cells, phys):
                if _cell_dim(block) == int(v[1]):
                    sel = np.asarray(tags).ravel() == int(v[0])
                    if np.any(sel):
                        sets.setdefault(str(name), []).append(np.asarray(block.data)[sel].ravel())
    return {k: np.unique(np.concatenate(v)).astype(np.int64) for k, v in sets.items()}


def mesh_from_meshio(
    m: meshio.Mesh,
    *,
    region_key: str | None = None,
    region_names: Sequence[str] | Mapping[int, str] | None = None,
    source: str = "mesh",
) -> Mesh:
    """Build a validated :class:`~tissuejax.mesh.Mesh` from a ``meshio.Mesh``.

    Collects all ``tetra`` blocks (and ``hexahedron`` blocks, Kuhn-split into six
    tetrahedra each, with a warning); lower-dimensional cells are ignored.  Region tags
    come from cell data ``region_key`` or the first of :data:`REGION_KEYS` present, else
    from named cell sets that partition the cells (Abaqus ``*ELSET``); distinct tag values
    (plus those named in Gmsh ``$PhysicalNames``) are mapped in increasing order to
    0..K-1.  Names come from ``region_names`` (a sequence in that order, or a mapping
    tag value -> name), else from the file, else ``"region<value>"``.  Coordinates are
    taken as metres.  Raises :class:`MeshError` for 2-D points, unsupported or missing
    volume cells and every check of :meth:`Mesh.from_tets`.
    """
    points = _check_points(m.points, source)
    vol: list[int] = []
    unsupported: dict[str, int] = {}
    surface: dict[str, int] = {}
    for i, block in enumerate(m.cells):
        n = len(block.data)
        if block.type in ("tetra", "hexahedron"):
            vol.append(i)
        elif _cell_dim(block) == 3 and n:
            unsupported[block.type] = unsupported.get(block.type, 0) + n
        elif _cell_dim(block) == 2 and n:
            surface[block.type] = surface.get(block.type, 0) + n
    if unsupported:
        raise MeshError(
            f"{source}: unsupported volume cell type(s) ({_describe(unsupported)}); tissuejax needs "
            "linear 4-node tetrahedra (8-node hexahedra are split automatically): convert the mesh "
            "to linear tetrahedra, e.g. `gmsh in.msh -order 1 -o out.msh` for second-order elements, "
            "or re-mesh wedges/pyramids/polyhedra with tetrahedra only (gmsh -3, TetGen)"
        )
    n_vol = sum(len(m.cells[i].data) for i in vol)
    if n_vol == 0:
        if surface:
            raise MeshError(f"{source} contains only surface cells ({_describe(surface)}) and no tetrahedra; use read_surface for surface-only models or tetrahedralise it (gmsh -3, TetGen)")
        raise MeshError(f"{source}: the mesh is empty ({points.shape[0]} points, no tetrahedra); check that the file was exported with its volume elements")

    found = _region_tags(m, vol, region_key, source)
    tets, tags = [], []
    n_hex = 0
    for j, i in enumerate(vol):
        data = np.asarray(m.cells[i].data, dtype=np.int64)
        tag = found[0][j] if found is not None else np.zeros(len(data), dtype=np.int64)
        if m.cells[i].type == "hexahedron":
            n_hex += len(data)
            data = _split_hexahedra(data, source)
            tag = np.repeat(tag, _KUHN_POSITIVE.shape[0])
        tets.append(data)
        tags.append(tag)
    if n_hex:
        warnings.warn(
            f"{source}: split {n_hex} hexahedra into {6 * n_hex} tetrahedra (Kuhn split along each cell's 0-6 diagonal)",
            stacklevel=3,
        )
    tet_arr = np.concatenate(tets)
    tag_arr = np.concatenate(tags)

    file_names = found[1] if found is not None else {}
    values = sorted(set(np.unique(tag_arr).tolist()) | (set(file_names) if found is not None else set()))
    if region_names is not None:
        if isinstance(region_names, Mapping):
            names = [str(region_names.get(v, file_names.get(v, f"region{v}"))) for v in values]
        else:
            names = [str(s) for s in region_names]
            if len(names) != len(values):
                raise MeshError(f"{source}: {len(names)} region names given for {len(values)} region tags {values}; give one name per tag (in increasing tag order) or a mapping tag -> name")
    elif found is None:
        names = ["default"]
    else:
        names = [file_names.get(v, f"region{v}") for v in values]
    regions = np.searchsorted(np.asarray(values, dtype=np.int64), tag_arr).astype(np.int32)
    return Mesh.from_tets(points, tet_arr, regions, tuple(names), node_sets=_lower_dim_node_sets(m))


def read_mesh(
    path: PathLike,
    *,
    region_key: str | None = None,
    region_names: Sequence[str] | Mapping[int, str] | None = None,
    file_format: str | None = None,
) -> Mesh:
    """Read a tetrahedral (or linear hexahedral) volume mesh; coordinates in metres.

    Any volume format meshio reads works: Gmsh 2.2 / 4.1 ``.msh``, ``.vtu``, legacy
    ``.vtk``, Medit ``.mesh``/``.meshb``, Abaqus ``.inp``, XDMF ``.xdmf``, ...; the format
    comes from the extension unless ``file_format`` (a meshio format name, e.g.
    ``"gmsh"``) is given.  Region tags and names: see :func:`mesh_from_meshio`.  Named
    lower-dimensional Gmsh physical groups and Abaqus ``*NSET`` become ``node_sets``.

    Raises ``FileNotFoundError`` for a missing file and :class:`MeshError` for an unknown
    extension, an unreadable file, 2-D points, higher-order or non-tetrahedral volume
    cells, surface-only or empty meshes and any invalid element.
    """
    m, p = _read_meshio(path, file_format, "read", _VOLUME_HELP)
    return mesh_from_meshio(m, region_key=region_key, region_names=region_names, source=str(p))


# ----------------------------------------------------------------------------------------
# writing
def _write_format(path: Path, file_format: str | None, what: str, help_text: str) -> str:
    if file_format:
        fmt = file_format
    else:
        fmts: list[str] = []
        ext = ""
        for suffix in reversed(path.suffixes):  # longest known compound extension wins
            ext = (suffix + ext).lower()
            if ext in _WRITE_DEFAULT:
                fmts = [_WRITE_DEFAULT[ext]]
            elif ext in meshio.extension_to_filetypes:
                fmts = list(meshio.extension_to_filetypes[ext])
        if not fmts:
            raise _unknown_extension(path, what, help_text)
        fmt = fmts[0]
    if fmt in _MULTI_FILE_FORMATS:
        raise MeshError(f"cannot write {path} as {fmt!r}: that format spreads over several files; write .vtu or .msh instead")
    return fmt


def _safe_set_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name) or "region"


def _gmsh_ascii_safe(a: np.ndarray) -> np.ndarray:
    # meshio's ascii Gmsh data writer formats values with {!r}: under NumPy >= 2 a NumPy
    # scalar prints as "np.float64(1.5)", which no reader parses.  Python scalars print
    # plainly (and exactly), so hand it an object array of them.
    return np.array(np.asarray(a).tolist(), dtype=object)


def mesh_to_meshio(
    mesh: Mesh,
    *,
    point_data: Mapping[str, np.ndarray] | None = None,
    cell_data: Mapping[str, np.ndarray] | None = None,
    file_format: str | None = None,
) -> meshio.Mesh:
    """A ``meshio.Mesh`` of the tetrahedra with the region tags stored the way
    ``file_format`` (a meshio format name; ``None``: generic cell data ``region``) keeps
    them: see the module docstring.  ``point_data`` arrays are (N, ...) per node and
    ``cell_data`` arrays (T, ...) per tetrahedron, in SI units."""
    n, t = mesh.n_nodes, mesh.n_tets
    reg = np.asarray(mesh.regions, dtype=np.int64)
    cd: dict[str, list[np.ndarray]] = {}
    field_data: dict[str, np.ndarray] = {}
    cell_sets: dict[str, list[np.ndarray]] = {}
    point_sets: dict[str, np.ndarray] = {}
    gmsh = file_format in ("gmsh22", "gmsh")
    if gmsh:
        field_data = {name: np.array([k + 1, 3]) for k, name in enumerate(mesh.region_names)}
        if file_format == "gmsh22":
            cd["gmsh:physical"] = [(reg + 1).astype(np.int32)]
            cd["gmsh:geometrical"] = [(reg + 1).astype(np.int32)]
        else:  # one entity; tags as an $ElementData view
            cd["gmsh:geometrical"] = [np.ones(t, dtype=np.int32)]
            cd["region"] = [reg + 1]
    elif file_format == "medit":
        cd["medit:ref"] = [reg.astype(np.int32)]
    elif file_format == "abaqus":
        for k, name in enumerate(mesh.region_names):
            idx = np.nonzero(reg == k)[0]
            if idx.size:
                cell_sets[_safe_set_name(name)] = [idx]
        point_sets = {_safe_set_name(k): np.asarray(v) for k, v in mesh.node_sets.items() if len(v)}
    else:
        cd["region"] = [reg.astype(np.int32)]
    pd: dict[str, np.ndarray] = {}
    for key, value in (point_data or {}).items():
        a = np.asarray(value)
        if a.shape[:1] != (n,):
            raise MeshError(f"point_data {key!r} has shape {a.shape}; expected one entry per node ({n}, ...)")
        pd[key] = a
    for key, value in (cell_data or {}).items():
        a = np.asarray(value)
        if a.shape[:1] != (t,):
            raise MeshError(f"cell_data {key!r} has shape {a.shape}; expected one entry per tetrahedron ({t}, ...)")
        if key in cd:
            raise MeshError(f"cell_data key {key!r} is reserved for the region tags in this format; rename it")
        cd[key] = [a]
    if gmsh and _WRITE_KWARGS[file_format].get("binary") is False:
        pd = {k: _gmsh_ascii_safe(v) for k, v in pd.items()}
        cd = {k: v if k.startswith("gmsh:") else [_gmsh_ascii_safe(v[0])] for k, v in cd.items()}
    return meshio.Mesh(
        np.asarray(mesh.nodes, dtype=np.float64),
        [("tetra", np.asarray(mesh.tets, dtype=np.int64))],
        point_data=pd,
        cell_data=cd,
        field_data=field_data,
        point_sets=point_sets,
        cell_sets=cell_sets,
    )


def write_mesh(
    path: PathLike,
    mesh: Mesh,
    *,
    point_data: Mapping[str, np.ndarray] | None = None,
    cell_data: Mapping[str, np.ndarray] | None = None,
    file_format: str | None = None,
) -> Path:
    """Write the tetrahedra, region tags (and optional per-node ``point_data`` /
    per-tetrahedron ``cell_data``, SI units) atomically to ``path``; returns the path.

    The format comes from the extension (``.msh`` is Gmsh 2.2 ascii; ``file_format="gmsh"``
    gives Gmsh 4.1) unless ``file_format`` names a meshio writer.  Coordinates are written
    in metres at full double precision by all the formats of :func:`read_mesh`; the tags
    round-trip through :func:`read_mesh`.  Parent directories are created; the file
    appears only once it is complete (see :func:`atomic_path`).
    """
    path = Path(path)
    fmt = _write_format(path, file_format, "write", _VOLUME_HELP)
    m = mesh_to_meshio(mesh, point_data=point_data, cell_data=cell_data, file_format=fmt)
    with atomic_path(path) as tmp:
        meshio.write(tmp, m, file_format=fmt, **_WRITE_KWARGS.get(fmt, {}))
    return path


# ----------------------------------------------------------------------------------------
# surfaces
def read_surface(path: PathLike, *, file_format: str | None = None) -> SurfaceMesh:
    """Read a triangle surface (coordinates in metres).

    OBJ, STL (ascii or binary; meshio merges the repeated vertices of each facet), PLY,
    OFF, and the triangles of ``.vtk``/``.vtu``/``.msh`` files.  Quads and polygons are
    split into triangles (fan from their first vertex); nodes no triangle references are
    dropped.  Raises :class:`MeshError` for files without triangles (a volume-only file:
    use ``read_mesh(path).surface_mesh()``), higher-order surface cells and degenerate
    triangles.
    """
    m, p = _read_meshio(path, file_format, "read surface", _SURFACE_HELP)
    source = str(p)
    points = _check_points(m.points, source)
    tris: list[np.ndarray] = []
    volume: dict[str, int] = {}
    other: dict[str, int] = {}
    for block in m.cells:
        data = np.asarray(block.data, dtype=np.int64)
        if not len(data):
            continue
        if block.type in _SURFACE_TYPES or block.type.startswith("polygon"):
            k = data.shape[1]  # fan triangulation (a quad gives (0,1,2), (0,2,3))
            tris.extend(np.stack([data[:, 0], data[:, j], data[:, j + 1]], axis=1) for j in range(1, k - 1))
        elif _cell_dim(block) == 2:
            other[block.type] = other.get(block.type, 0) + len(data)
        elif _cell_dim(block) == 3:
            volume[block.type] = volume.get(block.type, 0) + len(data)
    if other:
        raise MeshError(f"{source}: unsupported surface cell type(s) ({_describe(other)}); convert the surface to linear triangles (e.g. gmsh -order 1)")
    if not tris:
        hint = f"it holds volume cells ({_describe(volume)}): use read_mesh(path).surface_mesh() for its boundary" if volume else "export the surface as triangles (or quads)"
        raise MeshError(f"{source} contains no surface triangles; {hint}")
    tri = np.concatenate(tris)
    used = np.unique(tri)
    if used.size and (used[0] < 0 or used[-1] >= points.shape[0]):
        raise MeshError(f"{source}: triangles reference nodes outside 0..{points.shape[0] - 1}; the file is corrupt")
    remap = np.full(points.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    return SurfaceMesh.from_triangles(points[used], remap[tri])


def write_surface(path: PathLike, surface: SurfaceMesh | Mesh, *, file_format: str | None = None) -> Path:
    """Write a triangle surface atomically (a :class:`Mesh` writes its boundary surface);
    returns the path.  The format comes from the extension: ``.stl`` is ascii STL (exact
    doubles; binary STL would round to float32), ``.ply`` binary PLY with doubles,
    ``.obj``, ``.off``, ``.vtk``, ``.vtu``, ``.msh`` (Gmsh 2.2 ascii)."""
    path = Path(path)
    if isinstance(surface, Mesh):
        surface = surface.surface_mesh()
    fmt = _write_format(path, file_format, "write surface", _SURFACE_HELP)
    tri = np.asarray(surface.triangles, dtype=np.int32)  # PLY has no 64-bit indices
    cd = {}
    if fmt in ("gmsh22", "gmsh"):  # else meshio warns about missing tags
        cd = {"gmsh:physical": [np.ones(len(tri), np.int32)], "gmsh:geometrical": [np.ones(len(tri), np.int32)]}
    m = meshio.Mesh(np.asarray(surface.nodes, dtype=np.float64), [("triangle", tri)], cell_data=cd)
    with atomic_path(path) as tmp:
        meshio.write(tmp, m, file_format=fmt, **_WRITE_KWARGS.get(fmt, {}))
    return path
