"""Contact in motion (issue 24): the IPC barrier keeps surfaces apart through a fast impact and
through a fold of a beam onto itself.  Both runs take minutes on a 2-core machine (most of it
compiling the contact solve), so they run under ``-m slow``.

References nobody here wrote: the independent edge–triangle intersection test
(:func:`tissuejax.collision.contact.intersections`, exact segment–triangle crossings, not the
barrier's distance code), free flight under gravity (dv = −g dt per implicit Euler step), and
the same fold without the contact term, which does pass through itself.

Measured (2-core CPU shared with other jobs, load average 6-8, float64):

* block_on_block (5 m/s, dt = 1/60 s, 0.25 s): 24 s build + first compile, 135 s in all.  The
  impact step does not converge at the full dt (the line search of the CCD-bounded step fails)
  and is taken in halves, as :func:`tissuejax.scene.run.run_scene` does: 19 accepted sub-steps
  for 15 steps, 189 Newton iterations.  Closest approach 4.1e-4 m (dhat 5e-4 m), never an
  intersection; the block rebounds at up to 1.28 m/s and its energy falls from 0.348 J to
  0.026 J (implicit Euler's numerical damping), then it flies ballistically.
* hairpin (174 nodes) closed by a force on its free arm, 8 load steps: without the self-contact
  (16 s) the free arm's end sinks 2.7 mm through the clamped one (intersections from load 5/8
  on); with it (183 s, mostly compiling) the ends stop 9.7e-5 m apart (dhat 1e-4 m).
"""

from __future__ import annotations

import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax import mesh as tm
from tissuejax import output, scene
from tissuejax.collision import contact
from tissuejax.scene.run import run_scene

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

pytestmark = pytest.mark.slow

_min_distance = jax.jit(contact.min_distance)


def _step_halving(step, state, h: float, levels: int, on_step) -> tuple:
    """One implicit step of size h, retried as two half steps when Newton does not converge
    (the rule of the scene runner); ``on_step(state, info)`` sees every accepted sub-step."""
    new, info = step(state, h)
    if bool(info.converged):
        on_step(new, info)
        return new, [info]
    if levels == 0:
        raise AssertionError(f"implicit step of {h:.3g} s did not converge after halving: status {int(info.status)}")
    mid, i1 = _step_halving(step, state, 0.5 * h, levels - 1, on_step)
    end, i2 = _step_halving(step, mid, 0.5 * h, levels - 1, on_step)
    return end, i1 + i2


# -- a block dropped at 5 m/s onto another ---------------------------------------------------
def test_block_dropped_at_5_m_per_s_never_interpenetrates_and_rebounds():
    """block_on_block as shipped (barrier, implicit Euler dt = 1/60 s, 0.25 s): at every
    accepted (sub-)step no edge crosses a triangle and the smallest distance stays > 0; the
    block does reach the barrier (distance < dhat), rebounds with less kinetic and potential
    energy than it came with (restitution < 1), never sinks below the base's top surface, and
    flies freely between the impacts (dv_z = −g dt per step)."""
    t0 = time.perf_counter()
    sc = scene.builtin("block_on_block")
    built = scene.build(sc)
    (bc,) = built.contacts
    assert bc.method == "barrier"
    term = built.system.bodies[built.system.names.index(bc.name)]
    p = built.params[bc.name]
    dhat = float(p["dhat"])
    g = 9.81
    base, block = (np.asarray(b.nodes) for b in built.bodies)
    m = np.asarray(built.system.mass)[block]
    M = m.sum()
    X = np.asarray(built.mesh.nodes)
    top = base[X[base, 2] > 0.02 - 1e-9]  # the base's top face at rest
    dt = jnp.float64

    def step(st, h):
        return built.step(built.params, st, jnp.asarray(h, dt), jnp.asarray(-1, jnp.int32))

    log = {"dmin": [], "t": [], "vz": [], "zc": [], "energy": [], "zlow": [], "iters": 0, "substeps": 0}

    def check(st, info):
        x, v = np.asarray(st.x), np.asarray(st.v)
        hits = contact.intersections(x, bc.surfaces)
        assert len(hits) == 0, f"t = {float(st.t):.4g} s: {len(hits)} edge–triangle intersections"
        d = float(_min_distance(st.x, term, p))  # +inf when no pair is within dhat
        assert d > 0, f"t = {float(st.t):.4g} s: distance {d}"
        log["dmin"].append(d)
        log["t"].append(float(st.t))
        log["vz"].append(float(np.sum(m * v[block, 2]) / M))
        log["zc"].append(float(np.sum(m * x[block, 2]) / M))
        log["energy"].append(float(0.5 * np.sum(m * np.sum(v[block] ** 2, axis=1)) + M * g * log["zc"][-1]))
        # every block node stays above the lowest point of the base's top face (the block's
        # footprint lies inside the base's: below it would be inside the base)
        log["zlow"].append(float(x[block, 2].min() - x[top, 2].min()))
        if info is not None:
            log["iters"] += int(info.iterations)
            log["substeps"] += 1

    state = built.state0
    check(state, None)
    t_built = time.perf_counter() - t0
    frames = [0]
    for _ in range(built.n_steps):
        state, infos = _step_halving(step, state, built.dt, sc.solver.halvings, check)
        frames.append(len(log["t"]) - 1)
    wall = time.perf_counter() - t0
    dmin = np.asarray(log["dmin"])
    vz = np.asarray(log["vz"])
    E = np.asarray(log["energy"])
    print(
        f"\nblock_on_block: build {t_built:.1f} s, total {wall:.1f} s, {log['substeps']} accepted sub-steps for {built.n_steps} steps, "
        f"{log['iters']} Newton iterations, closest approach {dmin.min():.4g} m (dhat {dhat:.3g} m), rebound v_z {vz.max():.3f} m/s, "
        f"energy {E[0]:.4g} J -> {E[-1]:.4g} J"
    )
    assert np.all(np.isfinite(E))
    # it reached contact: the barrier was active (closest approach within dhat) ...
    i_contact = int(np.argmax(dmin < dhat))
    assert dmin[i_contact] < dhat and dmin.min() > 1e-3 * dhat
    # ... and it rebounded: upward velocity after the impact, below the impact speed
    assert vz[0] == pytest.approx(-5.0)
    up = vz > 0.1
    assert up.any() and int(np.argmax(up)) > i_contact
    assert 0.1 < vz.max() < 5.0
    # energy (kinetic + gravity of the block) never exceeds the start: no energy from contact
    assert np.all(E <= E[0] * (1 + 1e-9))
    # nothing sinks below the base's top face; the base's top moves by less than its thickness
    assert min(log["zlow"]) > 0
    # free flight between contacts: frames with no pair within dhat before and after follow
    # dv_z = −g dt exactly (implicit Euler on a free body under gravity, elastic modes aside)
    fr = np.asarray(frames)
    free = [k for k in range(3, len(fr) - 1) if np.all(np.isinf(dmin[fr[k - 1] : fr[k + 1] + 1]))]
    # (full implicit steps at the impact damp the rebound strongly: the block may stay within
    # d̂ of the base, then there is no free frame to check)
    if free:
        dv = np.diff(vz[fr])[np.asarray(free) - 1]
        np.testing.assert_allclose(dv, -g * built.dt, rtol=1e-3)
    assert state.t == pytest.approx(sc.solver.duration)


# -- a beam folded onto itself ---------------------------------------------------------------
_A, _RC, _T, _W = 0.024, 0.0025, 0.002, 0.006  # arm length, centre-line bend radius, thickness, width [m]


def _write_hairpin(path) -> None:
    """A hairpin (a beam folded in a U): a 2 × 6 mm strip, 24 mm arms 3 mm apart joined by a
    half ring of centre-line radius 2.5 mm; the box generator's cells (28 × 1 × 2) mapped
    along the centre line, written as a VTU file for the scene's ``mesh = { file }``."""
    import meshio

    S = 2 * _A + np.pi * _RC
    m = tm.box(28, 1, 2, size=(S, _W, _T))
    s, y, r = m.nodes.T
    off = r - _T / 2  # along the outward normal of the U (r = 0: its inner side)
    x, z = s.copy(), -off
    ring = (s > _A) & (s < _A + np.pi * _RC)
    th = -np.pi / 2 + (s - _A) / _RC
    x[ring], z[ring] = _A + (_RC + off[ring]) * np.cos(th[ring]), _RC + (_RC + off[ring]) * np.sin(th[ring])
    arm = s >= _A + np.pi * _RC
    x[arm], z[arm] = _A - (s[arm] - _A - np.pi * _RC), 2 * _RC + off[arm]
    meshio.write(str(path), meshio.Mesh(np.stack([x, y, z], axis=1), [("tetra", m.tets)]))


HAIRPIN = """
[scene]
name = "hairpin"
[[body]]
name = "beam"
law = "stable_neohookean"
mesh = {{ file = "hairpin.vtu" }}
material = {{ E = 1e5, nu = 0.3, rho = 1000.0 }}
[[constraint]]
type = "fixed"
nodes = {{ max = [1e-9, inf, 0.0011] }}   # the lower arm's end clamped
[[load]]
type = "force"
name = "close"
nodes = {{ min = [-1e-9, -inf, 0.0039], max = [1e-9, inf, inf] }}   # the upper arm's end
force = [0.0, 0.0, -4e-4]
{contact}
[solver]
type = "static"
linear = "cg"
precond = "block_jacobi"
rtol = 1e-6
max_iter = 60
load_steps = 8
omega_min = 0.001   # the CCD bound can cut a step below 1/16; let the line search halve on
[output]
xdmf = false
plot = false
"""

SELF = """
[[contact]]
name = "self"
bodies = ["beam"]
self = true
method = "barrier"
dhat = 1e-4
"""


def test_a_beam_folded_onto_itself_by_its_ends_does_not_pass_through_itself(tmp_path):
    """A hairpin clamped at the end of one arm and closed by a downward force on the end of the
    other (static, 8 load steps): without self-contact the free arm sinks through the clamped
    one (edge–triangle intersections on the single surface); with ``self = true`` barrier
    contact no load step has an intersection and the arms stop within dhat of each other."""
    _write_hairpin(tmp_path / "hairpin.vtu")
    runs = {}
    for label, table in (("free", ""), ("self", SELF)):
        sc = scene.parse_scene(tomllib.loads(HAIRPIN.format(contact=table)), base_dir=tmp_path)
        t0 = time.perf_counter()
        with pytest.warns(UserWarning, match="re-oriented"):  # the mapped box's tets come out inverted
            built = scene.build(sc)
        summary = run_scene(built, tmp_path / label, progress=False)
        wall = time.perf_counter() - t0
        assert summary["status"] == "completed", summary["message"]
        res = output.read_results(tmp_path / label / "results.h5")
        X = np.asarray(built.mesh.nodes)
        surf = built.contacts[0].surfaces[0] if built.contacts else contact.surface_of("beam", built.mesh.surface, X)
        hits = [len(contact.intersections(x, [surf])) for x in res["positions"]]
        upper = (X[:, 0] < 1e-9) & (X[:, 2] > 0.0039)
        lower = (X[:, 0] < 1e-9) & (X[:, 2] < 0.0011)
        gap = [float(x[upper, 2].min() - x[lower, 2].max()) for x in res["positions"]]
        runs[label] = (hits, gap, built, res)
        print(f"\nhairpin {label}: {wall:.1f} s, {summary['newton_iterations']} Newton iterations, intersections per frame {hits}, end gap {[f'{g:.2e}' for g in gap]} m")
    hits, gap, _, _ = runs["free"]
    assert hits[0] == 0 and hits[-1] > 0 and gap[-1] < -0.5 * _T  # the free arm passed through the other
    hits, gap, built, res = runs["self"]
    assert all(h == 0 for h in hits)
    term = built.system.bodies[built.system.names.index("self")]
    dhat = float(built.params["self"]["dhat"])
    d = [float(_min_distance(jnp.asarray(x), term, built.params["self"])) for x in res["positions"]]
    assert min(d) > 0 and d[-1] < dhat  # in contact at the end, never touching
    assert 0 < gap[-1] < 5 * dhat  # the ends rest on each other across the barrier
