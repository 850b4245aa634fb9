"""Outputs of a run (tissuejax.output): XDMF series through meshio's reader, the HDF5
results schema and its errors, state checkpoints, PNG plots, the progress bar, and
atomicity (a failing write leaves neither a final nor a temporary file)."""

from __future__ import annotations

import io
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from helpers import xdmf_layout
from tissuejax import mesh as tm
from tissuejax.output import (
    FORMAT_VERSION,
    Progress,
    ResultsError,
    XdmfSeriesWriter,
    load_state,
    plot_series,
    read_results,
    save_state,
    write_results,
    write_xdmf_series,
)


@pytest.fixture(scope="module")
def mesh():
    m = tm.beam((4, 2, 2))
    regions = (m.nodes[m.tets].mean(axis=1)[:, 0] > 0.05).astype(np.int32)  # two regions
    return tm.Mesh.from_tets(m.nodes, m.tets, regions, ("base", "tip"), node_sets=m.node_sets)


def _frames(mesh, f=4):
    X = mesh.nodes
    times = np.linspace(0.0, 0.3, f)
    # bending-like motion: z displacement growing with x and with time
    pos = np.stack([X + np.outer(X[:, 0] ** 2 * 10 * k, [0.0, 0.0, -1.0]) for k in range(f)])
    return times, pos


def _read_series(path):
    with meshio.xdmf.TimeSeriesReader(path) as r:
        points, cells = r.read_points_cells()
        frames = [r.read_data(k) for k in range(r.num_steps)]
    return points, cells, frames


def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if ".tmp-" in p.name)


# ----------------------------------------------------------------------------------------
# XDMF
def test_xdmf_round_trip(mesh, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # meshio's own writer would drop NAME.h5 in the cwd
    out = tmp_path / "out"
    times, pos = _frames(mesh)
    force = np.random.default_rng(0).normal(size=(len(times), mesh.n_nodes, 3))
    mu = np.linspace(1e3, 2e3, mesh.n_tets)
    p = write_xdmf_series(out / "run.xdmf", mesh, times, pos, point_data={"force": force}, cell_data={"mu": mu})
    assert p == out / "run.xdmf"
    assert sorted(x.name for x in out.iterdir()) == ["run.h5", "run.xdmf"]
    assert [x.name for x in tmp_path.iterdir()] == ["out"]
    assert "run.h5:/" in p.read_text() and ".tmp-" not in p.read_text()

    points, cells, frames = _read_series(p)
    np.testing.assert_array_equal(points, mesh.nodes)  # rest geometry
    assert len(cells) == 1 and cells[0].type == "tetra"
    np.testing.assert_array_equal(cells[0].data, mesh.tets)
    assert len(frames) == len(times)
    for k, (t, pd, cd) in enumerate(frames):
        assert t == times[k]
        np.testing.assert_array_equal(pd["u"], pos[k] - mesh.nodes)
        np.testing.assert_array_equal(pd["force"], force[k])
        np.testing.assert_array_equal(cd["region"][0], mesh.regions)
        np.testing.assert_array_equal(cd["mu"][0], mu)
    with h5py.File(out / "run.h5") as h:  # static cell data stored once, not per frame
        assert len(h) == 2 + 2 * len(times) + 2


def test_xdmf_incremental_writer(mesh, tmp_path):
    times, pos = _frames(mesh, 5)
    path = tmp_path / "inc.xdmf"
    with XdmfSeriesWriter(path, mesh) as w:
        for t, x in zip(times, pos):
            w.write(t, x, speed=np.full(mesh.n_nodes, t))
            assert not path.exists() and not path.with_suffix(".h5").exists()  # published on close
        assert w.n_frames == 5
        assert _leftovers(tmp_path) and all(n.startswith(".inc.tmp-") for n in _leftovers(tmp_path))
    assert _leftovers(tmp_path) == []
    _, _, frames = _read_series(path)
    assert [f[0] for f in frames] == list(times)
    np.testing.assert_allclose(frames[-1][1]["u"], pos[-1] - mesh.nodes, rtol=0, atol=0)
    np.testing.assert_array_equal(frames[2][1]["speed"], times[2])


def test_xdmf_failure_leaves_nothing(mesh, tmp_path):
    times, pos = _frames(mesh)
    path = tmp_path / "fail.xdmf"
    with pytest.raises(RuntimeError, match="solver blew up"):
        with XdmfSeriesWriter(path, mesh) as w:
            w.write(times[0], pos[0])
            w.write(times[1], pos[1])
            raise RuntimeError("solver blew up")
    assert list(tmp_path.iterdir()) == []
    # a failure on a bad frame inside write_xdmf_series: same
    with pytest.raises(ValueError, match="increase strictly"):
        write_xdmf_series(path, mesh, times[::-1].copy(), pos)
    assert list(tmp_path.iterdir()) == []
    # an existing series survives a failed rewrite untouched
    write_xdmf_series(path, mesh, times, pos)
    before = (path.read_bytes(), path.with_suffix(".h5").read_bytes())
    with pytest.raises(KeyboardInterrupt):
        with XdmfSeriesWriter(path, mesh) as w:
            w.write(0.0, pos[0])
            raise KeyboardInterrupt
    assert (path.read_bytes(), path.with_suffix(".h5").read_bytes()) == before
    assert _leftovers(tmp_path) == []
    w.abort()  # idempotent after abort


def test_xdmf_explicit_close_and_errors(mesh, tmp_path):
    times, pos = _frames(mesh)
    w = XdmfSeriesWriter(tmp_path / "a.xmf", mesh)
    w.write(times[0], pos[0])
    with pytest.raises(ValueError, match="positions have shape"):
        w.write(times[1], pos[1][:-1])
    with pytest.raises(ValueError, match="reserved"):
        w.write(times[1], pos[1], u=pos[1])
    with pytest.raises(ValueError, match="point data 'bad'"):
        w.write(times[1], pos[1], bad=np.zeros((mesh.n_nodes, 4)))
    assert w.close() == tmp_path / "a.xmf" and w.close() == tmp_path / "a.xmf"
    with pytest.raises(ResultsError, match="closed"):
        w.write(1.0, pos[0])
    _, _, frames = _read_series(tmp_path / "a.xmf")
    assert len(frames) == 1
    w2 = XdmfSeriesWriter(tmp_path / "b.xdmf", mesh)
    w2.write(0.0, pos[0])
    w2.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5", "a.xmf"]
    with pytest.raises(ValueError, match=r"\.xdmf or \.xmf"):
        XdmfSeriesWriter(tmp_path / "c.vtu", mesh)
    with pytest.raises(ValueError, match="reserved"):
        XdmfSeriesWriter(tmp_path / "c.xdmf", mesh, cell_data={"region": mesh.regions})
    assert _leftovers(tmp_path) == []


def test_xdmf_layout_and_triangle_surfaces(mesh, tmp_path):
    """Tetrahedra and triangle surfaces share the layout without meshio's static mesh grid (which
    ParaView's XDMF reader shows as a second, never-moving block): the Domain holds the run id
    and the temporal collection only, frame 0 holds Topology and Geometry inline, the later
    frames XInclude them.  A SurfaceMesh series reads back as triangles with u = x − X and
    per-triangle cell data; positions of another size and a non-mesh are refused."""
    times, pos = _frames(mesh, 3)
    surf = mesh.surface_mesh()
    keep = np.unique(mesh.surface)  # surface_mesh re-indexes the boundary nodes in this order
    spos = pos[:, keep]
    area = np.linalg.norm(np.cross(*(surf.nodes[surf.triangles[:, k]] - surf.nodes[surf.triangles[:, 0]] for k in (1, 2))), axis=1) / 2
    write_xdmf_series(tmp_path / "vol.xdmf", mesh, times, pos)
    with XdmfSeriesWriter(tmp_path / "surf.xdmf", surf, cell_data={"area": area}, run_id="abc") as w:
        for t, x in zip(times, spos):
            w.write(t, x, speed=np.full(len(keep), t))
    vol, sur = xdmf_layout(tmp_path / "vol.xdmf"), xdmf_layout(tmp_path / "surf.xdmf")
    for lay in (vol, sur):
        assert lay["domain"] == [("Grid", "Collection", "Temporal"), ("Information", None, None)]
        assert lay["names"] == ["step0", "step1", "step2"]
        assert lay["first"] == ("Uniform", ("Geometry", "Topology"), ())
        (later,) = lay["later"]
        assert later[:2] == ("Uniform", ()) and "/Grid[1]/" in later[2][0]
    assert vol["later"] == sur["later"] and vol["topology"] == {"Tetrahedron"} and sur["topology"] == {"Triangle"}
    points, cells, frames = _read_series(tmp_path / "surf.xdmf")
    np.testing.assert_array_equal(points, surf.nodes)
    assert len(cells) == 1 and cells[0].type == "triangle"
    np.testing.assert_array_equal(cells[0].data, surf.triangles)
    for k, (t, pd, cd) in enumerate(frames):
        assert t == times[k] and set(cd) == {"area"}
        np.testing.assert_array_equal(pd["u"], spos[k] - surf.nodes)
        np.testing.assert_array_equal(pd["speed"], times[k])
        np.testing.assert_array_equal(cd["area"][0], area)
    with h5py.File(tmp_path / "surf.h5") as h:
        assert h.attrs["run_id"] == "abc"
    with pytest.raises(ValueError, match=r"positions have shape .*expected \(F, N, 3\)"):
        write_xdmf_series(tmp_path / "bad.xdmf", surf, times, pos)
    with pytest.raises(ValueError, match="one entry per triangle"):
        XdmfSeriesWriter(tmp_path / "bad.xdmf", surf, cell_data={"area": area[:-1]})
    with pytest.raises(TypeError, match="SurfaceMesh"):
        XdmfSeriesWriter(tmp_path / "bad.xdmf", (surf.nodes, surf.triangles))
    assert not list(tmp_path.glob("bad*")) and _leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------
# results file
def _results_kwargs(mesh):
    times, pos = _frames(mesh, 6)
    f = len(times)
    rng = np.random.default_rng(1)
    return dict(
        times=times,
        positions=pos,
        tool_forces=rng.normal(size=(f, 2, 3)),
        tool_positions=rng.normal(size=(f, 2, 3)),
        tool_names=["probe", "grasper"],
        tool_contact_facets=rng.integers(0, 40, size=(f, 2)),
        tool_contact_area=rng.random((f, 2)) * 1e-4,
        tool_contact_zones=rng.integers(0, 3, size=(f, 2)),
        solver_stats={
            "iterations": np.arange(f, dtype=np.int64),
            "residual": np.logspace(-3, -9, f),
            "inner_iterations": np.full(f, 7, dtype=np.int32),
            "converged": np.array([True] * (f - 1) + [False]),
        },
        outputs={"tip_deflection": -np.linspace(0, 1e-3, f), "tip_xyz": rng.normal(size=(f, 3))},
        params={
            "muscle": {"mu": np.full(mesh.n_tets, 3e3), "lam": np.float64(2e4), "law": "stable_neo_hookean"},
            "gravity": np.array([0.0, 0.0, -9.81]),
            "empty": {},
            "skipped": None,
        },
        scene_text='[scene]\nname = "cantilever"\n# ünïcode\n',
        status="diverged",
        message="residual NaN at step 6",
    )


def test_results_round_trip(mesh, tmp_path):
    kw = _results_kwargs(mesh)
    big = np.zeros((6, 3000, 3))  # compressible: gzip applies above 16 KiB
    kw["positions"] = big + 0.5
    p = write_results(tmp_path / "sub" / "run.h5", **kw)
    assert _leftovers(p.parent) == []
    r = read_results(p)
    for key in ("times", "positions", "tool_forces", "tool_positions", "tool_contact_facets", "tool_contact_area", "tool_contact_zones"):
        np.testing.assert_array_equal(r[key], kw[key])
    assert r["tool_names"] == ["probe", "grasper"]
    assert set(r["solver_stats"]) == set(kw["solver_stats"])
    for k, v in kw["solver_stats"].items():
        np.testing.assert_array_equal(r["solver_stats"][k], v)
        assert r["solver_stats"][k].dtype == v.dtype
    for k, v in kw["outputs"].items():
        np.testing.assert_array_equal(r["outputs"][k], v)
    prm = r["params"]
    np.testing.assert_array_equal(prm["muscle"]["mu"], kw["params"]["muscle"]["mu"])
    assert prm["muscle"]["lam"] == 2e4 and prm["muscle"]["law"] == "stable_neo_hookean"
    np.testing.assert_array_equal(prm["gravity"], [0.0, 0.0, -9.81])
    assert prm["empty"] == {} and "skipped" not in prm
    assert r["scene_text"] == kw["scene_text"]
    assert (r["status"], r["message"]) == ("diverged", "residual NaN at step 6")
    a = r["attrs"]
    assert a["format"] == "tissuejax-results" and a["format_version"] == FORMAT_VERSION == 1
    assert a["n_frames"] == 6
    for pkg in ("tissuejax", "jax", "numpy", "h5py", "meshio", "python"):
        assert a[f"{pkg}_version"] and a[f"{pkg}_version"] != "not installed"
    assert a["created_utc"].endswith("+00:00") and a["machine"] and a["platform"]
    with h5py.File(p) as h:
        assert h["positions"].compression == "gzip"
        assert h["times"].compression is None
    assert read_results(p, load_positions=False)["positions"] is None


def test_results_minimal_and_namedtuple_params(tmp_path):
    from typing import NamedTuple

    class P(NamedTuple):
        mu: np.ndarray
        lam: np.ndarray

    p = write_results(tmp_path / "m.h5", times=np.array([0.0, 1.0]), params={"fem": P(np.ones(3), np.zeros(3))})
    r = read_results(p)
    assert r["positions"] is None and r["tool_forces"] is None and r["tool_names"] == []
    assert r["tool_contact_facets"] is None and r["tool_contact_area"] is None and r["tool_contact_zones"] is None  # files without them read
    assert r["solver_stats"] == {} and r["outputs"] == {} and r["scene_text"] == ""
    assert r["status"] == "completed"
    np.testing.assert_array_equal(r["params"]["fem"]["mu"], np.ones(3))
    # no frames at all (diverged on the first step) is still a valid file
    r0 = read_results(write_results(tmp_path / "z.h5", times=[], positions=np.zeros((0, 5, 3)), status="diverged"))
    assert r0["times"].shape == (0,) and r0["positions"].shape == (0, 5, 3)
    # default tool names
    r1 = read_results(write_results(tmp_path / "t.h5", times=[0.0], tool_forces=np.zeros((1, 2, 3))))
    assert r1["tool_names"] == ["tool0", "tool1"]


def test_results_write_validation(mesh, tmp_path):
    kw = _results_kwargs(mesh)
    bad = [
        ({"status": "done"}, "status 'done'"),
        ({"times": np.zeros((2, 2))}, "times must be"),
        ({"positions": kw["positions"][:-1]}, "positions has shape"),
        ({"tool_forces": np.zeros((6, 3, 3))}, "disagree on the number of tools"),
        ({"tool_names": ["one"]}, "1 tool_names for 2 tools"),
        ({"tool_contact_area": np.zeros((6, 3))}, "disagree on the number of tools"),
        ({"tool_contact_facets": np.zeros((6, 2, 1))}, r"expected \(F, n_tools\)"),
        ({"outputs": {"x": np.zeros(5)}}, r"outputs\['x'\] has shape"),
        ({"solver_stats": {"a/b": np.zeros(6)}}, "cannot name an HDF5 member"),
        ({"params": {"p": object()}}, "not numeric"),
    ]
    for change, match in bad:
        with pytest.raises(ResultsError, match=match):
            write_results(tmp_path / "bad.h5", **{**kw, **change})
    assert list(tmp_path.iterdir()) == []  # nothing written, not even temporaries


def test_results_read_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="results file not found"):
        read_results(tmp_path / "missing.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(ResultsError, match="not an HDF5 file"):
        read_results(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as h:
        h["x"] = 1
    with pytest.raises(ResultsError, match="not a tissuejax results file"):
        read_results(tmp_path / "other.h5")
    with pytest.raises(ResultsError, match="is a directory"):
        read_results(tmp_path)
    good = write_results(tmp_path / "good.h5", times=[0.0, 1.0], outputs={"y": [1.0, 2.0]})
    state = save_state(tmp_path / "state.h5", t=0.0, x=np.zeros((2, 3)), step=0, reason="x")
    with pytest.raises(ResultsError, match="not a tissuejax results file.*tissuejax-state"):
        read_results(state)

    def mutate(name, fn):
        p = tmp_path / name
        p.write_bytes(good.read_bytes())
        with h5py.File(p, "r+") as h:
            fn(h)
        return p

    with pytest.raises(ResultsError, match="missing dataset.*/times"):
        read_results(mutate("a.h5", lambda h: h.__delitem__("times")))
    with pytest.raises(ResultsError, match="missing group.*/params"):
        read_results(mutate("b.h5", lambda h: h.__delitem__("params")))
    with pytest.raises(ResultsError, match="newer than this tissuejax"):
        read_results(mutate("c.h5", lambda h: h.attrs.__setitem__("format_version", 99)))
    with pytest.raises(ResultsError, match="attribute 'status'"):
        read_results(mutate("d.h5", lambda h: h.attrs.__delitem__("status")))

    def truncate_output(h):
        del h["outputs/y"]
        h["outputs/y"] = np.zeros(3)

    with pytest.raises(ResultsError, match="/outputs/y has shape"):
        read_results(mutate("e.h5", truncate_output))


def test_results_write_failure_keeps_old_file(tmp_path, monkeypatch):
    p = write_results(tmp_path / "r.h5", times=[0.0], message="old")
    import tissuejax.output.results as res

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(res, "write_tree", boom)
    with pytest.raises(OSError, match="disk full"):
        write_results(p, times=[0.0, 1.0], message="new")
    assert read_results(p)["message"] == "old"
    assert _leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------
# state
def test_state_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    x, v = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    p = save_state(
        tmp_path / "ckpt" / "last_good.h5",
        t=0.125,
        x=x,
        v=v,
        step=42,
        reason="diverged: Newton residual is NaN",
        extra={"tool": {"position": np.ones(3)}, "dt": 1e-3},
    )
    s = load_state(p)
    assert s["t"] == 0.125 and s["step"] == 42 and s["reason"] == "diverged: Newton residual is NaN"
    np.testing.assert_array_equal(s["x"], x)
    np.testing.assert_array_equal(s["v"], v)
    np.testing.assert_array_equal(s["extra"]["tool"]["position"], np.ones(3))
    assert s["extra"]["dt"] == 1e-3
    assert s["attrs"]["format"] == "tissuejax-state" and "jax_version" in s["attrs"]
    s2 = load_state(save_state(tmp_path / "s2.h5", t=1, x=x, step=0, reason="interrupted"))
    assert s2["v"] is None and s2["extra"] == {}
    with pytest.raises(ResultsError, match="v has shape"):
        save_state(tmp_path / "bad.h5", t=0, x=x, v=v[:3], step=0, reason="")
    with pytest.raises(ResultsError, match=r"expected \(N, 3\)"):
        save_state(tmp_path / "bad.h5", t=0, x=x[:, :2], step=0, reason="")
    with pytest.raises(ResultsError, match="not a tissuejax state file"):
        load_state(write_results(tmp_path / "res.h5", times=[0.0]))
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path / "nope.h5")
    assert not (tmp_path / "bad.h5").exists() and _leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------
# plot
def test_plot_series_png(tmp_path):
    pytest.importorskip("matplotlib")
    t = np.linspace(0, 1, 30)
    p = plot_series(
        tmp_path / "plots" / "tip.png",
        t,
        {"FEM": -1e-3 * t**2, "springs": -1.1e-3 * t**2},
        "time [s]",
        "tip deflection [m]",
        "cantilever",
    )
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert p.stat().st_size > 1000 and _leftovers(p.parent) == []
    with pytest.raises(ValueError, match="shape"):
        plot_series(tmp_path / "bad.png", t, {"y": t[:-1]}, "x", "y", "")
    assert not (tmp_path / "bad.png").exists()


def test_plot_series_without_matplotlib(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_mpl(name, *a, **k):
        if name.startswith("matplotlib"):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_mpl)
    with pytest.raises(ImportError, match=r"pip install 'tissuejax\[plot\]'"):
        plot_series(tmp_path / "x.png", [0, 1], {"y": [0, 1]}, "x", "y", "t")


# ----------------------------------------------------------------------------------------
# progress
def test_progress_non_tty_prints_at_most_ten_lines():
    buf = io.StringIO()
    with Progress(1000, "static solve", file=buf) as bar:
        for i in range(1000):
            bar.update(residual=1.0 / (i + 1))
    lines = buf.getvalue().splitlines()
    assert 1 <= len(lines) <= 11 and "\r" not in buf.getvalue()
    assert lines[0].startswith("static solve:  10%") and "100/1000" in lines[0]
    assert "100%" in lines[-1] and "1000/1000" in lines[-1] and "residual=0.001" in lines[-1]
    assert "it/s" in lines[-1] or "s/it" in lines[-1]


def test_progress_tty_disabled_and_unknown_total(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    with Progress(50, "run", file=tty, min_interval=0.0) as bar:
        for _ in range(50):
            bar.update(step="x")
    out = tty.getvalue()
    assert out.count("\r") == 51 and out.endswith("\n") and out.count("\n") == 1
    assert "100%" in out.rsplit("\r", 1)[-1] and "50/50" in out
    tty2 = Tty()  # rate limit: 10 Hz means one draw for a fast loop (+ the final one)
    with Progress(10**5, file=tty2) as bar:
        for _ in range(10**4):
            bar.update()
    assert tty2.getvalue().count("\r") <= 3
    silent = io.StringIO()
    with Progress(10, file=silent, enabled=False) as bar:
        bar.update(10)
    assert silent.getvalue() == ""
    unknown = io.StringIO()
    with Progress(None, "frames", file=unknown) as bar:
        bar.update(3)
    assert unknown.getvalue().splitlines() == [unknown.getvalue().strip()] and "frames: 3 it" in unknown.getvalue()
    closed = io.StringIO()
    bar = Progress(10, file=closed)
    closed.close()
    bar.update(5)  # a closed stream disables the bar instead of raising
    bar.close()
    assert not bar.enabled
