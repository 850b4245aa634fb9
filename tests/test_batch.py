"""Batch sweeps (tissuejax.batch): vmapped chunks equal the per-scenario solves, resumption
neither loses nor repeats scenarios, failures are recorded, sweep files are validated
strictly, and a Dask cluster gives the same file.

Every run uses one small static scene (the beam sag on a 6x2x2 mesh, CG, two load steps) so
the vmapped solve, the unbatched loop and the scene runner each compile once."""

from __future__ import annotations

import json
import sys

import h5py
import jax
import numpy as np
import pytest

from tissuejax import batch
from tissuejax.batch import execute, plan
from tissuejax import scene as sc

COMMON = """set = ["body.0.mesh.res=[6, 2, 2]", "solver.linear=\\"cg\\"", "solver.max_iter=12", "solver.halvings=1", "solver.load_steps=2"]"""

SWEEP = f"""
[sweep]
name = "beam_test"
scene = "beam_sag"
{COMMON}
chunk = 4

[[parameter]]
key = "body.0.material.E"
name = "E"
values = [30e3, 50e3, 80e3]

[[parameter]]
key = "gravity.g"
name = "g"
values = [[0.0, 0.0, -9.81], [0.0, 0.0, -15.0]]
"""


def _rows(path):
    r = batch.read_batch(path)
    return r


@pytest.fixture(scope="module")
def sweep():
    return batch.load_sweep(SWEEP)


@pytest.fixture(scope="module")
def full(sweep, tmp_path_factory):
    """The uninterrupted vmapped run (the reference of the other tests)."""
    path = tmp_path_factory.mktemp("batch") / "full.h5"
    summary = batch.run_sweep(sweep, path, progress=False, threads=1)
    return path, summary


def test_vmapped_equals_loop_and_scene_runner(sweep, full, tmp_path):
    path, summary = full
    assert summary["status"] == "completed" and summary["completed"] == 6 and summary["chunk"] == 4 and summary["chunks"] == 2
    assert summary["structural"] == []  # E and g change values only: one vmapped group
    a = _rows(path)
    assert list(a["path"]) == ["vmap"] * 6
    assert np.all(a["done"])
    loop_path = tmp_path / "loop.h5"
    b_sum = batch.run_sweep(sweep, loop_path, loop=True, progress=False)
    assert b_sum["completed"] == 6
    b = _rows(loop_path)
    assert list(b["path"]) == ["loop"] * 6
    tip_a, tip_b = a["probes"]["tip_deflection"], b["probes"]["tip_deflection"]
    assert tip_a.shape == (6, 3)  # rest frame + two load steps
    np.testing.assert_allclose(tip_a, tip_b, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(a["probes"]["clamp_reaction"], b["probes"]["clamp_reaction"], rtol=1e-7, atol=1e-9)
    # batched reductions round differently, so the Newton/CG paths may take an iteration
    # more or less to reach the same tolerance
    assert np.all(np.abs(a["newton_iterations"] - b["newton_iterations"]) <= 0.25 * b["newton_iterations"])
    # physics: the sag is linear in g/E to first order -> stiffer and lighter sags less
    tip = tip_a[:, -1]
    assert np.all(tip < 0)
    assert tip[0] < tip[2] < tip[4] and tip[1] < tip[0]
    # the clamp carries the weight: its z reaction (sum of dE/dx_z, the force the support
    # applies) balances m g at full load
    b0 = sc.build(sweep.scene(0))
    weight = float(np.sum(np.asarray(b0.system.mass))) * 9.81
    np.testing.assert_allclose(a["probes"]["clamp_reaction"][0, -1], weight, rtol=1e-3)
    # and the scene runner itself (tissuejax run) gives the same result for one scenario
    summ = sc.run_scene(sweep.scene(3), tmp_path / "run3", progress=False)
    assert summ["status"] == "completed"
    np.testing.assert_allclose(tip_b[3, -1], summ["probes"]["tip_deflection"], rtol=1e-9)
    np.testing.assert_allclose(b["probes"]["clamp_reaction"][3, -1], summ["probes"]["clamp_reaction"], rtol=1e-7)
    assert abs(int(b["newton_iterations"][3]) - summ["newton_iterations"]) <= 2
    np.testing.assert_allclose(a["parameters"]["E"], [30e3, 30e3, 50e3, 50e3, 80e3, 80e3])


def test_resume_after_interrupt_equals_uninterrupted(sweep, full, tmp_path):
    ref = _rows(full[0])
    path = tmp_path / "r.h5"
    first: list[int] = []

    def stop(number, rows):
        first.extend(rows)
        raise KeyboardInterrupt  # after the first committed chunk

    s1 = batch.run_sweep(sweep, path, on_chunk=stop, progress=False, threads=1)
    assert s1["status"] == "interrupted" and s1["done"] == 4 and s1["pending"] == 2
    with h5py.File(path, "r") as f:
        assert int(np.sum(f["done"][()])) == 4
    with pytest.raises(batch.SweepError, match="--resume"):
        batch.run_sweep(sweep, path, progress=False)
    second: list[int] = []
    s2 = batch.run_sweep(sweep, path, resume=True, on_chunk=lambda n, rows: second.extend(rows), progress=False)
    assert s2["status"] == "completed" and s2["ran"] == 2 and s2["skipped"] == 4
    assert sorted(first + second) == list(range(6)) and not set(first) & set(second)  # no repeats, no losses
    r = _rows(path)
    assert np.all(r["done"]) and list(r["status"]) == ["completed"] * 6
    np.testing.assert_allclose(r["probes"]["tip_deflection"], ref["probes"]["tip_deflection"], rtol=1e-9)
    # XLA's multi-threaded CPU reductions are not bit-reproducible run to run: a residual at
    # the tolerance edge may take one Newton iteration more or less
    assert np.all(np.abs(r["newton_iterations"] - ref["newton_iterations"]) <= 2)
    # resuming a finished file runs nothing; a different sweep is refused
    s3 = batch.run_sweep(sweep, path, resume=True, progress=False)
    assert s3["ran"] == 0 and s3["skipped"] == 6
    other = batch.load_sweep(SWEEP.replace("80e3", "90e3"))
    with pytest.raises(batch.SweepError, match="different sweep"):
        batch.run_sweep(other, path, resume=True, progress=False)


def test_threads_equal_one_thread_and_survive_interrupts(sweep, full, tmp_path):
    """Chunks on two threads of this process give the rows of the one-thread run; an
    interrupt after the first commit keeps exactly the committed chunks, and --resume ends
    with the same file."""
    ref = _rows(full[0])
    path = tmp_path / "t.h5"
    s = batch.run_sweep(sweep, path, progress=False, threads=2)
    assert s["status"] == "completed" and s["threads"] == 2 and s["chunks"] == 2 and s["completed"] == 6
    r = _rows(path)
    assert list(r["path"]) == ["vmap"] * 6
    np.testing.assert_allclose(r["probes"]["tip_deflection"], ref["probes"]["tip_deflection"], rtol=1e-9)
    np.testing.assert_allclose(r["probes"]["clamp_reaction"], ref["probes"]["clamp_reaction"], rtol=1e-7, atol=1e-9)
    committed: list[list[int]] = []

    def stop(number, rows):
        committed.append(sorted(rows))
        raise KeyboardInterrupt

    path2 = tmp_path / "t2.h5"
    s1 = batch.run_sweep(sweep, path2, on_chunk=stop, progress=False, threads=2)
    assert s1["status"] == "interrupted" and len(committed) == 1
    with h5py.File(path2, "r") as f:
        assert sorted(np.flatnonzero(f["done"][()]).tolist()) == committed[0]  # the committed chunk, nothing else
    s2 = batch.run_sweep(sweep, path2, resume=True, progress=False, threads=2)
    assert s2["ran"] == 6 - len(committed[0]) and s2["completed"] == 6
    np.testing.assert_allclose(_rows(path2)["probes"]["tip_deflection"], ref["probes"]["tip_deflection"], rtol=1e-9)


def test_thread_errors_propagate_and_bad_threads(sweep, tmp_path, monkeypatch):
    real = execute._run_chunk

    def broken(payload):
        if payload["number"] == 1:
            raise RuntimeError("chunk 1 broke")
        return real(payload)

    monkeypatch.setattr(execute, "_run_chunk", broken)
    with pytest.raises(RuntimeError, match="chunk 1 broke"):
        batch.run_sweep(sweep, tmp_path / "e.h5", progress=False, threads=2)
    with h5py.File(tmp_path / "e.h5", "r") as f:  # what was committed stays, the broken chunk is not marked done
        done = np.asarray(f["done"][()], bool)
    assert not np.all(done)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(batch.SweepError, match="threads must be an integer"):
            batch.run_sweep(sweep, tmp_path / "b.h5", progress=False, threads=bad, overwrite=True)
    with pytest.raises(batch.SweepError, match="workers"):
        batch.run_sweep(sweep, tmp_path / "b.h5", progress=False, threads=2, dask="local", overwrite=True)


def test_static_step_calls_no_lapack_kernel():
    """The compiled solve of a contact scene has no LAPACK custom call.  LAPACK's batched
    eigh (once the contact Hessian's PSD clamp) splits its batch over XLA's intra-op pool and
    blocks a pool thread meanwhile: two chunks running on two threads of a 2-core machine
    then deadlocked, both pool threads waiting for each other (bench_batch.py hung with the
    CPU idle)."""
    assert "lapack" in jax.jit(jax.numpy.linalg.eigh).lower(jax.numpy.eye(3)[None]).as_text()  # the check can see one
    b = sc.build(batch.load_sweep("slab_materials").scene(0))
    assert b.scene.solver.newton.project == "auto" and b.tools  # the PSD re-solve branch and contact are compiled in
    leaves, treedef = plan.solver_leaves(b)
    names = tuple(t.name for t in b.tools)
    fn = execute._step_fn(b.scene.solver.newton, treedef, (), len(leaves), names, False)
    tnodes = tuple(jax.numpy.asarray(t.nodes, jax.numpy.int32) for t in b.tools)
    tweights = tuple(jax.numpy.asarray(t.weights, b.x_rest.dtype) for t in b.tools)
    ab = jax.numpy.asarray([0.0, 0.0], b.x_rest.dtype), jax.numpy.asarray([0.125, 1.0], b.x_rest.dtype)
    text = fn.lower([], leaves, tnodes, tweights, b.x_rest, *ab).as_text()
    assert "lapack" not in text.lower()


def test_similar_order_makes_chunks_of_neighbours():
    rng = np.random.default_rng(0)
    # two well separated clusters in (E, nu), interleaved in index order
    a = [(float(e), float(n)) for e, n in zip(rng.uniform(1e3, 2e3, 12), rng.uniform(0.30, 0.31, 12))]
    b = [(float(e), float(n)) for e, n in zip(rng.uniform(1e5, 2e5, 12), rng.uniform(0.45, 0.46, 12))]
    values = [v for pair in zip(a, b) for v in pair]
    order = batch.similar_order(values, [0, 1], 4)
    assert sorted(order) == list(range(24))  # a permutation: nothing lost or repeated
    chunks = [order[k : k + 4] for k in range(0, 24, 4)]
    assert all(len({i % 2 for i in c}) == 1 for c in chunks)  # every chunk from one cluster
    # on uniform random points the chunks are compact: their mean extent (sum of the
    # coordinate ranges) is about half that of index-order chunks (2 x 2 x 2 boxes of 8 points)
    pts = [tuple(map(float, p)) for p in rng.uniform(0.0, 1.0, (64, 3))]
    extent = lambda chs: np.mean([np.ptp(np.asarray([pts[i] for i in c]), axis=0).sum() for c in chs])  # noqa: E731
    o = batch.similar_order(pts, [0, 1, 2], 8)
    assert extent([o[k : k + 8] for k in range(0, 64, 8)]) < 0.6 * extent([list(range(k, k + 8)) for k in range(0, 64, 8)])
    # chunk-aligned splits: 20 scenarios in chunks of 8 give 8 + 8 + 4
    o = batch.similar_order([(float(k),) for k in range(20)], [0], 8)
    assert o == list(range(20))
    # non-numeric values are ranked by their text; no dims or tiny sweeps keep the index order
    assert sorted(batch.similar_order([([0, 0, -9.8],), ([0, 0, -15.0],), ([0, 0, -9.8],)], [0], 2)) == [0, 1, 2]
    assert batch.similar_order(values, [], 4) == list(range(24))
    assert batch.similar_order(values[:3], [0, 1], 4) == [0, 1, 2]


def test_cli_batch_resume_and_json(sweep, full, tmp_path, capsys):
    from tissuejax import cli

    path = tmp_path / "c.h5"
    path.write_bytes(full[0].read_bytes())
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(SWEEP)
    assert cli.main(["batch", str(sweep_file), "--out", str(path), "--resume", "--no-progress", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ran"] == 0 and out["completed"] == 6
    assert cli.main(["batch", str(sweep_file), "--out", str(path), "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err


def test_failed_scenario_is_recorded(tmp_path):
    # g = -3000 m/s^2 crushes the soft beam far beyond what 12 Newton iterations and one
    # halving reach: that scenario fails (SolverError from the scene runner's retry), the
    # others complete
    text = SWEEP.replace("[0.0, 0.0, -15.0]", "[0.0, 0.0, -3000.0]").replace("[30e3, 50e3, 80e3]", "[30e3, 50e3]")
    s = batch.run_sweep(batch.load_sweep(text), tmp_path / "f.h5", progress=False)
    assert s["status"] == "completed" and s["done"] == 4
    r = _rows(tmp_path / "f.h5")
    st = list(r["status"])
    assert st[0] == "completed" and st[2] == "completed"
    assert "failed" in st[1::2]
    k = st.index("failed")
    assert r["path"][k] == "single" and "diverged" in r["message"][k]
    assert np.all(r["done"])


def test_sweep_parsing(tmp_path):
    sw = batch.load_sweep(SWEEP)
    assert sw.n_scenarios == 6 and sw.names == ("E", "g")
    assert sw.overrides(1) == ("body.0.material.E=30000.0", "gravity.g=[0.0, 0.0, -15.0]")
    assert sw.scenario(5) == {"E": 80e3, "g": [0.0, 0.0, -15.0]}
    assert sw.scene(5).bodies[0].material.E == 80e3
    grid = batch.load_sweep(f'[sweep]\nscene = "beam_sag"\n{COMMON}\n[[parameter]]\nkey = "body.0.material.E"\nstart = 1e3\nstop = 1e5\nnum = 3\nspacing = "log"\n')
    np.testing.assert_allclose([v[0] for v in grid.values], [1e3, 1e4, 1e5])
    rnd = f"""[sweep]\nscene = "beam_sag"\n{COMMON}\nmode = "random"\nsamples = 50\nseed = 7
[[parameter]]\nkey = "body.0.material.E"\ndistribution = "log_uniform"\nlow = 1e3\nhigh = 1e5
[[parameter]]\nkey = "body.0.material.nu"\ndistribution = "uniform"\nlow = 0.3\nhigh = 0.45
[[parameter]]\nkey = "solver.load_steps"\nvalues = [1, 2]\n"""
    r1, r2 = batch.load_sweep(rnd), batch.load_sweep(rnd)
    assert r1.values == r2.values and r1.n_scenarios == 50
    E = np.array([v[0] for v in r1.values])
    nu = np.array([v[1] for v in r1.values])
    assert np.all((E >= 1e3) & (E <= 1e5)) and np.all((nu >= 0.3) & (nu <= 0.45))
    assert np.sum(E < 1e4) > 10 and np.sum(E > 1e4) > 10  # log-uniform: half the mass below the geometric mean
    assert {v[2] for v in r1.values} == {1, 2}
    assert batch.load_sweep(rnd.replace("seed = 7", "seed = 8")).values != r1.values
    # a sweep file on disk with a scene path relative to it
    (tmp_path / "scene.toml").write_text(sc.builtin_path("beam_sag").read_text())
    f = tmp_path / "sw.toml"
    f.write_text(SWEEP.replace('scene = "beam_sag"', 'scene = "scene.toml"'))
    assert batch.load_sweep(f).name == "beam_test" and batch.load_sweep(f).scene_source.endswith("scene.toml")
    assert "slab_materials" in batch.builtin_sweeps()
    ex = batch.load_sweep("slab_materials")
    assert ex.n_scenarios == 32 and ex.scene(0).bodies[0].mesh.kwargs["n_xy"] == (8, 8)


@pytest.mark.parametrize(
    "change, message",
    [
        (("chunk = 4", "chunck = 4"), "did you mean 'chunk'"),
        (('name = "E"', 'nmae = "E"'), "did you mean 'name'"),
        (("body.0.material.E", "body.0.material.EE"), "did you mean 'E'"),
        (("[30e3, 50e3, 80e3]", "[30e3, -5.0]"), "material.E must be > 0"),
        (('scene = "beam_sag"', 'scene = "beam_sagg"'), "did you mean 'beam_sag'"),
        (("chunk = 4", "chunk = 0"), "sweep.chunk must be >= 1"),
        (("chunk = 4", 'mode = "random"'), "sweep.samples is required"),
        (("chunk = 4", "seed = 3"), 'mode = "random" only'),
        (("values = [30e3, 50e3, 80e3]", "values = [30e3]\nlow = 1.0"), "belong to sweep.mode = 'random'"),
        (("values = [30e3, 50e3, 80e3]", "start = 1e3"), "stop is required"),
        (("values = [30e3, 50e3, 80e3]", "values = []"), "must not be empty"),
        (('key = "gravity.g"', 'key = "body.0.material.E"'), "swept twice"),
        (("body.0.mesh.res=[6, 2, 2]", "body.0.mesh.rez=[6, 2, 2]"), "did you mean 'res'"),
    ],
)
def test_sweep_validation_errors(change, message):
    old, new = change
    assert old in SWEEP
    with pytest.raises(batch.SweepError, match=message.replace("(", r"\(").replace("[", r"\[")):
        batch.load_sweep(SWEEP.replace(old, new, 1))


def test_chunk_choice():
    assert batch.choose_chunk(10_000_000, 256, budget=100_000_000, max_chunk=64) == 10  # memory-bound
    assert batch.choose_chunk(1000, 256, budget=10**9) == (batch.MAX_CHUNK_CPU if jax.default_backend() == "cpu" else batch.MAX_CHUNK)
    assert batch.choose_chunk(1000, 256, budget=10**9, max_chunk=64) == 64
    assert batch.choose_chunk(1000, 5, budget=10**9) == 5
    assert batch.choose_chunk(10**10, 256, budget=10**9) == 1
    b = sc.build(batch.load_sweep(SWEEP).scene(0))
    per = batch.scenario_bytes(b)
    T, N = b.mesh.n_tets, b.mesh.n_nodes
    assert per >= 8 * (2 * T * 144 + 120 * N)  # at least the element Hessians and vectors


def test_dask_local_cluster_equals_local(sweep, full, tmp_path):
    pytest.importorskip("distributed")
    path = tmp_path / "d.h5"
    s = batch.run_sweep(sweep, path, dask="local-threads", progress=False)
    assert s["status"] == "completed" and s["completed"] == 6
    a, d = _rows(full[0]), _rows(path)
    np.testing.assert_allclose(d["probes"]["tip_deflection"], a["probes"]["tip_deflection"], rtol=1e-9)
    assert np.all(np.abs(d["newton_iterations"] - a["newton_iterations"]) <= 2)
    assert list(d["path"]) == list(a["path"])


def test_dask_missing_gives_clear_error(sweep, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ImportError, match=r"tissuejax\[dask\]"):
        batch.run_sweep(sweep, tmp_path / "x.h5", dask="local", progress=False)


@pytest.mark.slow
def test_dask_process_cluster_equals_local(sweep, full, tmp_path):
    """A real LocalCluster: two worker processes, each building and compiling on its own."""
    pytest.importorskip("distributed")
    path = tmp_path / "p.h5"
    s = batch.run_sweep(sweep, path, dask="local", workers=2, progress=False)
    assert s["completed"] == 6
    a, d = _rows(full[0]), _rows(path)
    np.testing.assert_allclose(d["probes"]["tip_deflection"], a["probes"]["tip_deflection"], rtol=1e-9)
    assert np.all(np.abs(d["newton_iterations"] - a["newton_iterations"]) <= 2)


@pytest.mark.slow
def test_kill_and_resume_subprocess(sweep, full, tmp_path):
    """SIGKILL the command line mid-sweep (after the first commit), then --resume."""
    import os
    import signal
    import subprocess
    import time

    f = tmp_path / "s.toml"
    f.write_text(SWEEP.replace("chunk = 4", "chunk = 2"))
    out = tmp_path / "k.h5"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(p) for p in sys.path if p]))
    proc = subprocess.Popen([sys.executable, "-m", "tissuejax.cli", "batch", str(f), "--out", str(out), "--no-progress"], env=env)
    deadline = time.time() + 300
    while time.time() < deadline:
        if out.exists():
            try:
                with h5py.File(out, "r") as h:
                    if np.sum(h["done"][()]) >= 2:
                        break
            except OSError:
                pass
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with h5py.File(out, "r") as h:
        done = int(np.sum(h["done"][()]))
    assert 2 <= done <= 6
    s = batch.run_sweep(batch.load_sweep(f), out, resume=True, progress=False)
    assert s["skipped"] == done and s["ran"] == 6 - done and s["completed"] == 6
    np.testing.assert_allclose(_rows(out)["probes"]["tip_deflection"], _rows(full[0])["probes"]["tip_deflection"], rtol=1e-9)
