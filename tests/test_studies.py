"""The error-against-run-time study (issue 7 part 1): its small configuration runs and meets its
own invariants (monotone Pareto front, error decreasing with refinement on nested meshes, the
outputs written), plus the pieces it is made of checked against independent facts: P1
interpolation is exact for affine fields, the Sneddon sphere force reproduces VALIDATION §1.1,
the Pareto front equals a brute-force non-dominated set.  The full study is ``slow``."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

import tissuejax as tj
from tissuejax.studies import error_runtime, metrics, problems, report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_study")
    res = error_runtime.run_study(error_runtime.TINY, out, log=lambda *a: None, with_lem=False)
    return res, out


def test_tiny_study_writes_its_outputs(tiny):
    res, out = tiny
    for name in ("error_vs_runtime.csv", "error_vs_runtime.md", "summary.md", "meta.json", "pareto.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    with open(out / "error_vs_runtime.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(res["rows"]) == 6  # 2 meshes x 3 tolerances
    text = (out / "summary.md").read_text()
    assert "Pareto front" in text and "beam_sag" in text


def test_tiny_study_invariants(tiny):
    res, _ = tiny
    rows = res["rows"]
    assert all(r["converged"] for r in rows), [r["message"] for r in rows]
    assert error_runtime.check_invariants(rows, res["refs"]) == []
    # same law as the reference on nested meshes: the error falls with refinement (P1 is too stiff)
    for tol in error_runtime.DYN_TOLS:
        e = {r["res"]: r["err_obs"] for r in rows if r["tol"] == tol}
        assert e["8x2x2"] < 0.75 * e["4x1x1"], e
        l2 = {r["res"]: r["err_l2"] for r in rows if r["tol"] == tol}
        assert l2["8x2x2"] < l2["4x1x1"], l2
    # a tighter steady-state tolerance costs more steps and is closer to the converged answer
    for res_ in ("4x1x1", "8x2x2"):
        rr = sorted((r for r in rows if r["res"] == res_), key=lambda r: -r["tol"])
        assert [r["steps"] for r in rr] == sorted(r["steps"] for r in rr)
        tight = rr[-1]["obs"]
        assert abs(rr[0]["obs"] - tight) >= abs(rr[1]["obs"] - tight) - 1e-12
    # P1 coarse meshes are too stiff: the sag is under-predicted, not over-predicted
    assert all(abs(r["obs"]) < abs(r["obs_ref"]) for r in rows)


def test_pareto_front_is_the_nondominated_set():
    rng = np.random.default_rng(3)
    for _ in range(20):
        t, e = rng.random(30), rng.random(30)
        t[rng.integers(0, 30, 3)] = np.nan
        front = metrics.pareto_front(t, e)
        ok = np.isfinite(t)
        brute = [i for i in range(30) if ok[i] and not np.any(ok & (t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i])))]
        assert sorted(front) == sorted(brute)
        assert metrics.is_monotone_front(t, e, front)
    # a front with a dominated point on it is rejected
    assert not metrics.is_monotone_front([1.0, 2.0, 3.0], [0.5, 0.6, 0.1], [0, 1, 2])


def test_p1_interpolation_is_exact_for_affine_fields():
    mesh = tj.mesh.box(3, 2, 2, size=(0.03, 0.02, 0.02))
    A = np.array([[0.1, -0.2, 0.3], [0.0, 0.5, 0.1], [0.2, 0.1, -0.4]])
    b = np.array([1e-3, -2e-3, 5e-4])
    vals = mesh.nodes @ A.T + b
    pts = np.random.default_rng(0).random((50, 3)) * np.array([0.03, 0.02, 0.02])
    got = metrics.interpolate_p1(mesh.nodes, mesh.tets, vals, pts)
    np.testing.assert_allclose(got, pts @ A.T + b, atol=1e-14)


def test_relative_errors_norms():
    u_ref = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    u = u_ref + np.array([[0.1, 0, 0], [0, 0, 0]])
    l2, mx = metrics.relative_errors(u, u_ref, np.array([1.0, 1.0]))
    assert l2 == pytest.approx(0.1 / np.sqrt(5.0)) and mx == pytest.approx(0.05)


@pytest.mark.parametrize("nu,d,F_mN", [(0.45, 0.25e-3, 4.6497), (0.45, 1e-3, 36.6354), (0.49, 0.5e-3, 13.7326)])
def test_sneddon_sphere_force_matches_validation_table(nu, d, F_mN):
    assert error_runtime.sneddon_sphere_force(10e3, nu, 5e-3, d) * 1e3 == pytest.approx(F_mN, rel=2e-4)


def test_edge_moduli_and_spring_calibration():
    mesh = tj.mesh.layered_slab((0.01, 0.01), [("a", 0.005, 1), ("b", 0.005, 1)], n_xy=(2, 2))
    E_tet = np.where(mesh.regions == 0, 1e3, 1e5)
    E = problems.edge_moduli(mesh, E_tet)
    z = mesh.nodes[mesh.edges][:, :, 2]
    assert np.all(E[np.all(z <= 0.005 + 1e-12, axis=1)] < 1e5) and np.all(E[np.all(z >= 0.005 - 1e-12, axis=1)] > 1e3)
    assert np.allclose(E[np.all(z < 0.005 - 1e-9, axis=1) | np.all(z < 1e-12, axis=1)], 1e3)
    assert np.allclose(problems.edge_moduli(mesh, np.full(mesh.n_tets, 7.0)), 7.0)


def test_seed_comparison_reads_families():
    rows = [
        dict(scene="s", model="ms_linear", solver="a", res="base", converged=True, wall_s=1.0, err_obs=0.3),
        dict(scene="s", model="fem_linear", solver="a", res="base", converged=True, wall_s=3.0, err_obs=0.1),
        dict(scene="s", model="fem_neohookean", solver="a", res="base", converged=True, wall_s=4.0, err_obs=0.01),
    ]
    table, verdict = report.seed_comparison(rows)
    fam = {r["family"]: r for r in table}
    assert fam["MS"]["fastest_s"] == 1.0 and fam["FEM"]["best_err_not_ref_law"] == 0.1 and fam["FEM"]["best_err"] == 0.01
    assert "agrees with MS ++" in verdict and "FEM more realistic" in verdict


@pytest.mark.slow
def test_quick_study_cli(tmp_path):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "experiments", "error_vs_runtime.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=1800,
        env=dict(os.environ, PYTHONPATH=ROOT),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    d = tmp_path / "error_vs_runtime_quick"
    assert (d / "pareto.png").is_file() and (d / "summary.md").is_file()


_FULL_STUDY = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
from tissuejax.studies import error_runtime
res = error_runtime.run_study(error_runtime.FULL, sys.argv[1], log=lambda *a: None)
print(json.dumps({"problems": error_runtime.check_invariants(res["rows"], res["refs"]),
                  "scenes": sorted({r["scene"] for r in res["rows"]}),
                  "statuses": sorted({r["status"] for r in res["rows"]})}))
"""


@pytest.mark.slow
def test_full_study(tmp_path):
    """The full study in a fresh process: after the other ~28 slow tests in one pytest process,
    XLA's compiler crashed (SIGSEGV / SIGABRT inside ``backend_compile_and_load``) while
    compiling one of the study's solves — also at the commit before this test ran this way —
    while the study alone passes."""
    import json

    out = subprocess.run([sys.executable, "-c", _FULL_STUDY, str(tmp_path)], capture_output=True, text=True, timeout=3000, env=dict(os.environ, PYTHONPATH=ROOT))
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["problems"] == []
    assert set(res["scenes"]) == set(problems.SCENES)
    assert set(res["statuses"]) <= {"converged", "not converged", "diverged", "error"}
