"""The stability study (issue 7 part 2): each case of the small configuration ends as the table
says (clear errors where the library must refuse, detected divergence, finite restoring forces
for inversion-robust laws, never a silent NaN), and regression tests for the bugs the study
exposed.  The full sweep is ``slow``."""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from tissuejax import terms
from tissuejax.models import springs
from tissuejax.solvers import dynamic
from tissuejax.solvers import system as S
from tissuejax.studies import stability

EXPECTED = {
    ("time_step", "ms_linear", "explicit", 0.05): "clear error",  # dt above 2/omega_max is refused
    ("time_step", "ms_linear", "explicit_forward", 1e-4): "divergence detected",  # forward Euler blows up, detected
    ("inversion", "fem_neohookean", "prescribed path", None): "clear error",  # J <= 0: equinox error, not NaN
    ("inversion", "fem_stable_neohookean", "prescribed path", None): "converged",  # finite and restoring
    ("inversion", "fem_corotational", "prescribed path", None): "converged",
    ("masses", "ms_linear", "explicit", 0.0): "clear error",  # was silently frozen (fixed)
    ("masses", "ms_linear", "explicit", 1e-12): "bounded",
}


@pytest.fixture(scope="module")
def quick_records():
    return {c: stability.run_case(*c) for c in stability.QUICK_CASES}


def test_quick_plan_is_the_expected_table():
    assert set(stability.QUICK_CASES) == set(EXPECTED)


@pytest.mark.parametrize("case", list(EXPECTED), ids=lambda c: f"{c[0]}-{c[1]}-{c[2]}-{c[3]}")
def test_case_ends_as_the_table_says(quick_records, case):
    r = quick_records[case]
    assert r.outcome == EXPECTED[case], (r.outcome, r.detail)
    assert r.outcome not in ("SILENT NaN", "silently wrong")
    if r.outcome == "clear error":
        assert len(r.detail) > 30  # the message names the problem
    if case[0] == "inversion" and r.outcome == "converged":
        assert r.metric > 0  # restoring force on the inverted node [N]


def test_explicit_refusal_names_the_bound(quick_records):
    r = quick_records[("time_step", "ms_linear", "explicit", 0.05)]
    assert "stability bound" in r.detail and "implicit" in r.detail


def _two_springs(m_mid):
    X = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    body = springs.make_body(X, np.array([[0, 1], [1, 2]]), law="linear")
    p = springs.make_params(body, k=10.0)
    fixed = np.array([True, False, False])
    m = np.array([1e-3, m_mid, 1e-3])
    system = S.make_system([terms.spring_term("s", body)], m, fixed)
    x0 = jnp.asarray(X).at[2, 0].set(0.021)
    return system, {"s": p}, dynamic.initial_state(x0)


def test_regression_explicit_step_refuses_a_massless_free_node():
    """Found by the stability study: a free node with zero mass was silently frozen by
    explicit_step (its inverse mass was set to 0); now a clear runtime error."""
    system, params, s0 = _two_springs(0.0)
    step = jax.jit(lambda s: dynamic.explicit_step(system, params, s, 1e-4))
    with pytest.raises(Exception, match="positive mass at every free node"):
        jax.block_until_ready(step(s0))
    # a positive mass still steps, and the stretched spring pulls the middle node toward +x
    system, params, s0 = _two_springs(1e-3)
    s1 = jax.jit(lambda s: dynamic.explicit_step(system, params, s, 1e-4))(s0)
    assert float(s1.x[1, 0]) > 0.01 and np.all(np.isfinite(np.asarray(s1.x)))


@pytest.mark.slow
def test_full_stability_study(tmp_path):
    # drop the executables earlier tests compiled: in one pytest process after the full
    # error-against-run-time study, XLA's compiler once segfaulted here (2026-12-20); the same
    # sweep run alone (experiments/stability.py) passed
    jax.clear_caches()
    res = stability.run_stability("full", tmp_path, log=lambda *a: None)
    bad = [r for r in res["records"] if r.outcome in ("SILENT NaN", "silently wrong")]
    assert not bad, [(r.case, r.value, r.model, r.solver, r.detail) for r in bad]
    assert (tmp_path / "stability.csv").is_file() and (tmp_path / "stability.png").is_file()


def test_regression_baraff_witkin_scene_runs():
    """Found by the stability study: a scene with solver.baraff_witkin = true always 'diverged'
    (the single linearised iteration never reports "converged", so every step was halved until
    the run failed).  Now a finite one-iteration step is accepted; damped, the energy decays."""
    r = stability.run_case("time_step", "ms_linear", "implicit_bw", 0.05)
    assert r.outcome == "energy decays", (r.outcome, r.detail)
    assert -0.05 < r.metric < 0.0  # the tip sags (m), bounded


def test_regression_explicit_auto_step_accounts_for_later_contact():
    """Found by the stability study (tool driven at 0.1 m/s into a slab, explicit, dt = "auto"):
    the stable step was estimated with the tool where it starts (not touching), so the penalty
    stiffness of the later contact was missing and the run blew up.  Now the bound is taken over
    the trajectory's keyframes: smaller than with the tool kept away (the full-study case at
    0.1 m/s now ends bounded for every model, e.g. stable NH peak force 0.36 N)."""
    from tissuejax import scene as tscene

    raw = stability.tool_scene("ms_linear", "explicit", 0.1)
    touching = tscene.build(tscene.parse_scene(raw))
    away = dict(raw, tool=[dict(raw["tool"][0], trajectory={"type": "constant", "position": [0.01, 0.01, 0.05]})])
    free = tscene.build(tscene.parse_scene(away))
    assert touching.h_stable < 0.5 * free.h_stable, (touching.h_stable, free.h_stable)
    # it equals the bound with the tool at its deepest keyframe (the end of the linear path)
    p_end = touching.params_at(float(np.asarray(touching.tools[0].trajectory.times)[-1]))
    assert touching.h_stable == pytest.approx(float(dynamic.stable_time_step(touching.system, p_end, touching.x_rest)), rel=1e-9)


def test_regression_tool_faster_than_the_mesh_warns():
    """Found by the study: a sphere driven 2 mm in 2 µs (1000 m/s) with explicit steps crossed
    the whole indentation within one step and recorded 0 N without a word.  The scene now warns
    (naming the travel per step, the element size and a time step that resolves the contact)
    and the case ends as "clear warning"."""
    rec = stability.run_case("tool_speed", "fem_stable_neohookean", "explicit", 1000.0)
    assert rec.outcome == "clear warning", (rec.outcome, rec.detail)
    assert "per time step" in rec.detail and "solver.dt <=" in rec.detail
    # the suggested step resolves the contact: 0.25 h / v = 0.25 * 5 mm / 1000 m/s
    assert "1.25e-06 s" in rec.detail, rec.detail
