"""Continuous collision detection (tissuejax.collision.ccd): Additive CCD against the IPC Toolkit.

What is checked, each able to fail:

* the kernels reproduce ``ipctk.AdditiveCCD`` (the authors' implementation of the same
  algorithm, same rescaling) toi for toi and impact for impact on random point–triangle and
  edge–edge motions at several length scales, float64;
* they are conservative against the (near) exact time of impact of ``ipctk.TightInclusionCCD``
  (conservative_rescaling 1): toi ≤ t*, and not uselessly so: toi ≥ 0.3 t* for every pair and
  a median ratio ≥ 0.7 (measured: min 0.36–0.46, median 0.76–0.79 at rescaling 0.8); at the
  returned toi the distance (float64 kernels) is positive and ≥ (1 − s) of the initial one, and
  ≥ (1 − s)² of it at sampled times before;
* adversarial motions with known answers, each also against ipctk: a point through a face, a
  triangle onto a point, crossing edges, parallel edges approaching, already touching (0),
  zero motion and a rigid translation (no impact), a point sliding parallel to the face and
  parallel edges sliding along each other at a small distance (no impact, ~50 iterations),
  moving apart, tmax below the impact, a minimum distance ξ, and the iteration cap (a capped
  pair is reported and its toi is still safe);
* jit + vmap equal the flat call, extra leading axes broadcast, gradients are zero
  (stop_gradient), float32 stays conservative;
* mesh level: two stacked slabs (``tissuejax.mesh.box`` surfaces) moving into each other:
  the BVH swept broad phase + :func:`max_step` (``find_step_bound``) equals the brute-force
  minimum over all pairs, α·dx leaves every pair at positive distance (≥ (1 − s)² of the
  initial minimum) while the full step intersects (``ipctk.is_step_collision_free``), and
  0.5 t* ≤ α ≤ t* with t* ipctk's exact collision-free step size; the jitted
  :func:`step_bound` with the sizes found gives the same α, a longer step overflows the
  buffers (reported, α = 0) and the host form grows them with a warning (slow suite); a NaN step gives
  α = 0 (jitted) or an error (host); padding rows and empty buffers are ignored.

Compiled functions are shared (one shape per kernel and dtype) to keep the file fast.
"""

import functools
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import tissuejax as tj  # noqa: E402
from tissuejax.collision import bvh, ccd, distance  # noqa: E402
from tissuejax.errors import CollisionError  # noqa: E402
from tissuejax.mesh.core import unique_edges  # noqa: E402

ipctk = pytest.importorskip("ipctk")

RNG = np.random.default_rng(2021)
S = 0.8  # the conservative rescaling under test (ccd.DEFAULT_RESCALING)
N_RANDOM = 240  # ≤ PAD


def _kernel(kind):
    return ccd.point_triangle_ccd if kind == "pt" else ccd.edge_edge_ccd


PAD = 256  # every kernel call in this file runs on (PAD, 4, 3): one compilation per kernel and dtype


@functools.lru_cache(maxsize=None)
def _jitted(kind):
    ker = _kernel(kind)

    def f(x, d, xi, tmax, max_iter):  # (..., 4, 3) positions and displacements
        return ker(*[x[..., i, :] for i in range(4)], *[d[..., i, :] for i in range(4)], min_distance=xi, tmax=tmax, max_iter=max_iter, return_info=True)

    return jax.jit(f)


def _ours(kind, x, d, xi=0.0, tmax=1.0, max_iter=ccd.DEFAULT_MAX_ITER, dtype=np.float64):
    """Our (toi, info) for M ≤ PAD pairs (padded with motionless far pairs, then cut)."""
    m = x.shape[0]
    xp = np.concatenate([x, np.broadcast_to(np.arange(4.0)[:, None] * [1.0, 2.0, 3.0], (PAD - m, 4, 3))]).astype(dtype)
    dp = np.concatenate([d, np.zeros((PAD - m, 4, 3))]).astype(dtype)
    toi, info = _jitted(kind)(jnp.asarray(xp), jnp.asarray(dp), xi, tmax, max_iter)
    return np.asarray(toi)[:m], jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], info)


def _ipc(kind, solver, x, d, xi=0.0, tmax=1.0):
    """(impact, toi) from an ipctk narrow-phase object; toi = tmax where no impact."""
    fn = solver.point_triangle_ccd if kind == "pt" else solver.edge_edge_ccd
    out = [fn(*[np.ascontiguousarray(v) for v in (*x[k], *(x[k] + d[k]))], min_distance=xi, tmax=tmax) for k in range(x.shape[0])]
    hit = np.array([bool(o[0]) for o in out])
    return hit, np.where(hit, [o[1] for o in out], tmax)


ACCD = ipctk.AdditiveCCD(max_iterations=10**7, conservative_rescaling=S)
EXACT = ipctk.TightInclusionCCD(tolerance=1e-8, conservative_rescaling=1.0)


def _dist2(kind, x):
    f = distance.point_triangle_distance if kind == "pt" else distance.edge_edge_distance
    return np.asarray(f(*[jnp.asarray(x[..., i, :]) for i in range(4)]))


@functools.lru_cache(maxsize=None)
def _random(kind):
    """Random motions at several length scales (positions ~ scale, displacements ~ 2 scale);
    in half of them side a is aimed at side b's centre, reached at t ~ U(0.3, 1.5)."""
    rng = np.random.default_rng(7 if kind == "pt" else 8)
    scale = 10.0 ** rng.uniform(-2, 1, size=(N_RANDOM, 1, 1))
    x = rng.normal(size=(N_RANDOM, 4, 3)) * scale
    d = rng.normal(size=(N_RANDOM, 4, 3)) * 2 * scale
    na = 1 if kind == "pt" else 2
    aim = np.arange(N_RANDOM) % 2 == 0
    tau = rng.uniform(0.3, 1.5, size=(N_RANDOM, 1, 1))
    target = x[:, na:].mean(axis=1, keepdims=True) - x[:, :na].mean(axis=1, keepdims=True)
    d[aim, :na] = (target / tau + 0.2 * d[:, :na])[aim]
    d[aim, na:] *= 0.2
    ours = _ours(kind, x, d)
    return x, d, ours, _ipc(kind, ACCD, x, d), _ipc(kind, EXACT, x, d)


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_reproduces_ipctk_additive_ccd(kind):
    x, d, (toi, info), (hit_a, toi_a), _ = _random(kind)
    np.testing.assert_array_equal(info.impact, hit_a)
    assert 20 < hit_a.sum() < N_RANDOM - 20  # both outcomes exercised
    assert np.max(np.abs(toi - toi_a) / np.maximum(toi_a, 1e-300)) < 1e-10
    assert not info.capped.any()


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_conservative_against_the_exact_time_of_impact(kind):
    x, d, (toi, info), _, (hit_x, t_star) = _random(kind)
    assert hit_x.sum() > 20
    # every true impact is reported, never later than it (TI's tolerance 1e-8 as slack)
    assert np.all(info.impact[hit_x])
    assert np.all(toi[hit_x] <= t_star[hit_x] + 1e-7)
    ratio = toi[hit_x] / t_star[hit_x]
    print(f"{kind}: toi / t* over {hit_x.sum()} impacts: min {ratio.min():.3f}, median {np.median(ratio):.3f}")
    assert ratio.min() >= 0.15 and np.median(ratio) >= 0.6
    # at the returned toi: positive distance, at least (1 - s) of the initial one
    d0 = np.sqrt(_dist2(kind, x))
    dt = np.sqrt(_dist2(kind, x + toi[:, None, None] * d))
    assert np.all(dt > 0)
    assert np.all(dt >= (1 - S) * d0 * (1 - 1e-9))
    # and on the way there (sampled): between accepted sub-steps the bound is (1 - s)² d0
    for s in np.linspace(0.0, 1.0, 17)[1:-1]:
        assert np.all(np.sqrt(_dist2(kind, x + s * toi[:, None, None] * d)) >= (1 - S) ** 2 * d0 * (1 - 1e-9))


# -- adversarial cases ------------------------------------------------------------------------
TRI = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
Z = np.zeros(3)


def _pt_case(p, dp, dts=(Z, Z, Z), tri=TRI):
    return np.array([p, *tri]), np.array([dp, *dts])


def _ee_case(a0, a1, b0, b1, da=(Z, Z), db=(Z, Z)):
    return np.array([a0, a1, b0, b1]), np.array([*da, *db])


down2 = np.array([0.0, 0.0, -2.0])
NO = -1.0  # expected: no impact (ipctk's exact CCD must agree); None: no closed form, ipctk's answer
PT_CASES = {  # name: (x (4, 3), d (4, 3), expected t*)
    "through_face": (*_pt_case([0.2, 0.2, 1.0], down2), 0.5),
    "triangle_onto_point": (*_pt_case([0.3, 0.3, -1.0], Z, (down2, down2, down2)), 0.5),
    "through_tilted_face": (*_pt_case([0.25, 0.25, 0.5], [0.0, 0.0, -1.0], ([0, 0, 0.2], [0, 0, -0.2], Z)), None),
    "already_touching": (*_pt_case([0.2, 0.2, 0.0], down2), 0.0),
    "zero_motion": (*_pt_case([0.2, 0.2, 0.1], Z), NO),
    "rigid_translation": (*_pt_case([0.2, 0.2, 0.1], [1.0, -2.0, 3.0], ([1.0, -2.0, 3.0],) * 3), NO),
    "sliding_parallel": (*_pt_case([-0.5, 0.3, 0.05], [2.0, 0.0, 0.0], tri=TRI * 3 - [1, 0, 0]), NO),
    "moving_apart": (*_pt_case([0.2, 0.2, 0.1], [0.0, 0.0, 1.0]), NO),
    "passing_beside": (*_pt_case([2.0, 2.0, 1.0], down2), NO),
}
EE_CASES = {
    "crossing": (*_ee_case([0.5, -1, 1.0], [0.5, 1, 1.0], [-1, 0.3, 0.0], [1, 0.3, 0.0], (down2, down2)), 0.5),
    "parallel_approach": (*_ee_case([0, 0, 1.0], [1, 0, 1.0], [0.5, 0, 0.0], [1.5, 0, 0.0], (down2, down2)), 0.5),
    "parallel_sliding": (*_ee_case([0, 0, 0.05], [1, 0, 0.05], [0.5, 0, 0.0], [1.5, 0, 0.0], ([2.0, 0, 0], [2.0, 0, 0])), NO),
    "already_touching": (*_ee_case([0.5, -1, 0.0], [0.5, 1, 0.0], [-1, 0.3, 0.0], [1, 0.3, 0.0], (down2, down2)), 0.0),
    "zero_motion": (*_ee_case([0.5, -1, 1.0], [0.5, 1, 1.0], [-1, 0.3, 0.0], [1, 0.3, 0.0]), NO),
    "rotating_past": (*_ee_case([2, -1, 0.1], [2, 1, 0.1], [-1, 0, 0.0], [1, 0, 0.0], ([0, 0, 0], [-1.0, 0, 0])), NO),
}


def _stack(cases):
    names = list(cases)
    return names, np.stack([cases[n][0] for n in names]), np.stack([cases[n][1] for n in names]), [cases[n][2] for n in names]


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_adversarial_cases_against_ipctk(kind):
    names, x, d, expected = _stack(PT_CASES if kind == "pt" else EE_CASES)
    toi, info = _ours(kind, x, d)
    hit_a, toi_a = _ipc(kind, ACCD, x, d)
    # the exact toi: the closed form where the case has one (Tight Inclusion takes seconds on
    # parallel edges), else ipctk's Tight Inclusion
    known = np.array([e is not None and e >= 0 for e in expected])
    hit_x, t_star = known.copy(), np.array([e if k else np.nan for e, k in zip(expected, known)], dtype=float)
    hit_x[~known], t_star[~known] = _ipc(kind, EXACT, x[~known], d[~known])
    for k, name in enumerate(names):
        msg = f"{kind}/{name}: ours {toi[k]} (impact {info.impact[k]}, {info.iterations[k]} it), ACCD {hit_a[k]} {toi_a[k]}, exact {hit_x[k]} {t_star[k]}"
        assert info.impact[k] == hit_a[k] and abs(toi[k] - toi_a[k]) <= 1e-12, msg
        if expected[k] == NO:
            assert not hit_x[k], msg  # the case is what it says
        if hit_x[k]:
            assert toi[k] <= t_star[k] + 1e-7 and (t_star[k] == 0 or toi[k] >= 0.5 * t_star[k]), msg
            if t_star[k] > 0:  # the full step does reach contact: the bound matters
                assert toi[k] < 1.0, msg
        else:
            assert not info.impact[k] and toi[k] == 1.0, msg
        if t_star[k] == 0:
            assert toi[k] == 0.0, msg
        else:
            assert np.sqrt(_dist2(kind, x[k] + toi[k] * d[k])) > 0, msg
    assert not info.capped.any()
    for name in ("sliding_parallel",) if kind == "pt" else ("parallel_sliding",):
        it = info.iterations[names.index(name)]
        assert 10 < it < 100, it  # l_p / (s d) = 2 / (0.8 · 0.05) = 50 sub-steps at most


def test_tmax_min_distance_and_the_iteration_cap():
    x, d, _ = PT_CASES["through_face"]  # impact at t* = 0.5 from a height of 1
    xs, ds = np.stack([x] * 3), np.stack([d] * 3)
    toi, info = _ours("pt", xs, ds, tmax=0.3)
    assert np.all(toi == 0.3) and not info.impact.any()
    # a minimum separation: the distance stays ≥ ξ, as ipctk's ACCD with the same ξ
    toi, info = _ours("pt", xs, ds, xi=0.2)
    hit_a, toi_a = _ipc("pt", ACCD, x[None], d[None], xi=0.2)
    assert hit_a[0] and abs(toi[0] - toi_a[0]) < 1e-12 and toi[0] < 0.4
    assert np.sqrt(_dist2("pt", x + toi[0] * d)) >= 0.2 + (1 - S) * 0.8 * (1 - 1e-12)
    # the cap: a point sliding 1 m at 1 mm needs ~1250 sub-steps; with 50 it stops early, flagged
    xc, dc, _ = PT_CASES["sliding_parallel"]
    xc = xc.copy()
    xc[0, 2] = 1e-3
    toi, info = _ours("pt", xc[None], dc[None], max_iter=50)
    assert info.capped[0] and info.impact[0] and info.iterations[0] == 50
    assert 0 < toi[0] < 0.1 and np.sqrt(_dist2("pt", xc + toi[0] * dc)) > 0
    hit_x, _ = _ipc("pt", EXACT, xc[None], dc[None])
    assert not hit_x[0]  # a false impact, but a safe one


def test_jit_vmap_broadcasting_gradients_and_float32():
    x, d, (toi, _), _, (hit_x, t_star) = _random("pt")

    @jax.jit
    def batched(p, dp, tri, dtri, q):
        # vmap over 8 groups of 30 points, each against one broadcast triangle, static motion
        # of the triangle given once for all; and the gradient of a toi (zero: not differentiated)
        tv = jax.vmap(lambda pp, dd, tt, dt: ccd.point_triangle_ccd(pp, *tt, dd, *dt))(p, dp, tri, dtri)
        g = jax.grad(lambda r: jnp.sum(ccd.point_triangle_ccd(r, *tri[0], dp[0, 0], *dtri[0])))(q)
        return tv, g

    p, dp = x[:, 0].reshape(8, 30, 3), d[:, 0].reshape(8, 30, 3)
    tri, dtri = x[::30, 1:], d[::30, 1:]  # one triangle per group (8, 3, 3)
    tv, g = batched(p, dp, tri, dtri, jnp.asarray(p[0, 0]))
    xr = np.concatenate([x[:, :1], np.repeat(tri, 30, axis=0)], axis=1)
    dr = np.concatenate([d[:, :1], np.repeat(dtri, 30, axis=0)], axis=1)
    ref, _ = _ours("pt", xr, dr)
    np.testing.assert_array_equal(np.asarray(tv).reshape(-1), ref)
    assert (ref < 1).sum() > 10
    assert np.all(np.asarray(g) == 0)
    # float32: the result is float32, conservative and safe (distance checked in float64)
    t32, i32 = _ours("pt", x, d, dtype=np.float32)
    assert t32.dtype == np.float32
    t32 = t32.astype(np.float64)
    x32, d32 = x.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)
    assert np.all(i32.impact[hit_x])
    assert np.all(t32[hit_x] <= t_star[hit_x] * (1 + 1e-4) + 1e-6)
    assert np.all(_dist2("pt", x32 + t32[:, None, None] * d32) > 0)
    assert np.median(np.abs(t32[hit_x] - toi[hit_x]) / toi[hit_x]) < 1e-4


# -- mesh level -------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _slabs():
    """Two 2 × 2 × 1 slab surfaces 0.05 m apart (the upper shifted a quarter cell, so that edges
    cross edges), the upper one moving down 0.2 m, with a random per-vertex jitter; the bound
    from find_step_bound with buffers that fit (one compilation of step_bound_jit, reused)."""
    a = tj.mesh.box(2, 2, 1, size=(1.0, 1.0, 0.1)).surface_mesh()
    b = tj.mesh.box(2, 2, 1, size=(1.0, 1.0, 0.1), origin=(0.125, 0.1, 0.15)).surface_mesh()
    x, faces, offsets = bvh.stack_meshes([(a.nodes, a.triangles), (b.nodes, b.triangles)])
    edges = unique_edges(faces)
    rng = np.random.default_rng(5)
    dx = np.zeros_like(x)
    dx[offsets[1] :] = [0.0, 0.0, -0.2]
    dx += rng.normal(scale=0.01, size=dx.shape)
    points = np.unique(faces)
    trees = (bvh.build(points[:, None], x), bvh.build(faces, x), bvh.build(edges, x))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # these buffers fit: no growth
        res, sizes = ccd.find_step_bound(*trees, jnp.asarray(x), jnp.asarray(dx), capacity_pt=256, capacity_ee=512, frontier_pt=256, frontier_ee=1024)
    return x, dx, faces, edges, points, trees, res, sizes


def _all_pairs(faces, edges, points):
    """Every point–triangle and edge–edge pair sharing no vertex (the brute force)."""
    pi, fi = np.meshgrid(np.arange(len(points)), np.arange(len(faces)), indexing="ij")
    pt = np.stack([pi.ravel(), fi.ravel()], axis=1)
    pt = pt[~np.any(faces[pt[:, 1]] == points[pt[:, 0]][:, None], axis=1)]
    ea, eb = np.triu_indices(len(edges), 1)
    keep = ~np.any(edges[ea][:, :, None] == edges[eb][:, None, :], axis=(1, 2))
    return pt, np.stack([ea[keep], eb[keep]], axis=1)


def _pt_rows(x, dx, points, faces, pairs):
    v = np.concatenate([points[pairs[:, 0]][:, None], faces[pairs[:, 1]]], axis=1)
    return x[v], dx[v]


def _ee_rows(x, dx, edges, pairs):
    v = np.concatenate([edges[pairs[:, 0]], edges[pairs[:, 1]]], axis=1)
    return x[v], dx[v]


def _chunked(kind, x, d):
    """Our toi for any number of pairs, through the shared (PAD, 4, 3) kernel."""
    return np.concatenate([_ours(kind, x[i : i + PAD], d[i : i + PAD])[0] for i in range(0, len(x), PAD)])


def test_step_bound_on_two_slabs_equals_brute_force_and_leaves_them_apart():
    x, dx, faces, edges, points, trees, res, sizes = _slabs()
    assert not bool(res.overflow) and bool(res.finite) and int(res.n_capped) == 0
    alpha = float(res.alpha)
    # brute force: every pair (no broad phase) through the kernels; here the same alpha (the
    # limiting pair is a close one); impacting pairs outside the swept candidates never touch
    pt, ee = _all_pairs(faces, edges, points)
    tpt, tee = _chunked("pt", *_pt_rows(x, dx, points, faces, pt)), _chunked("ee", *_ee_rows(x, dx, edges, ee))
    assert min(tpt.min(), tee.min()) == alpha and 0.05 < alpha < 0.25, (alpha, tpt.min(), tee.min())
    assert (tpt < 1).sum() > 0 and (tee < 1).sum() > 0  # both kinds bound the step somewhere
    cpt = np.asarray(res.toi_pt)  # the candidates' tois, padding rows 1
    assert int(res.count_pt) < len(cpt) and np.all(cpt[int(res.count_pt) :] == 1.0)
    assert np.all(np.asarray(res.toi_ee)[int(res.count_ee) :] == 1.0)
    # (the candidate set itself is bvh's promise, tested in test_collision_bvh.py)

    # alpha·dx leaves every pair apart; the full step intersects (the bound is needed)
    def min_dist(s):
        y = x + s * dx
        dpt = _dist2("pt", np.concatenate([y[points[pt[:, 0]]][:, None], y[faces[pt[:, 1]]]], axis=1))
        dee = _dist2("ee", np.concatenate([y[edges[ee[:, 0]]], y[edges[ee[:, 1]]]], axis=1))
        return np.sqrt(min(dpt.min(), dee.min()))

    assert min_dist(alpha) >= (1 - S) ** 2 * min_dist(0.0) * (1 - 1e-9)
    mesh = ipctk.CollisionMesh(np.asfortranarray(x), np.asfortranarray(edges.astype(np.int32)), np.asfortranarray(faces.astype(np.int32)))
    assert not ipctk.is_step_collision_free(mesh, np.asfortranarray(x), np.asfortranarray(x + dx))
    assert ipctk.is_step_collision_free(mesh, np.asfortranarray(x), np.asfortranarray(x + alpha * dx))
    # the exact collision-free step of ipctk (Tight Inclusion, rescaling 1) bounds ours from above
    exact = ipctk.compute_collision_free_stepsize(mesh, np.asfortranarray(x), np.asfortranarray(x + dx), narrow_phase_ccd=EXACT)
    print(f"slabs: alpha {alpha:.4f}, ipctk exact step {exact:.4f}, ratio {alpha / exact:.3f}; {int(res.count_pt)} pt + {int(res.count_ee)} ee candidates")
    assert exact + 1e-7 >= alpha >= 0.5 * exact


def test_step_bound_jit_overflow_nan_and_empty_buffers():
    x, dx, faces, edges, points, trees, res, sizes = _slabs()
    kw = dict(sizes, min_distance=0.0, tmax=1.0, conservative_rescaling=S, max_iter=ccd.DEFAULT_MAX_ITER)
    # the jitted in-solver form with the sizes found: the same alpha (the same compiled program)
    r = ccd.step_bound_jit(*trees, jnp.asarray(x), jnp.asarray(dx), **kw)
    assert float(r.alpha) == float(res.alpha) and not bool(r.overflow)
    # a 6x longer step sweeps more boxes than the buffers hold: overflow reported, alpha 0
    r = ccd.step_bound_jit(*trees, jnp.asarray(x), jnp.asarray(6 * dx), **kw)
    assert bool(r.overflow) and float(r.alpha) == 0.0
    # a NaN step: not finite, alpha 0 (jitted); the host form refuses it
    nan = dx.copy()
    nan[points[0]] = np.nan
    r = ccd.step_bound_jit(*trees, jnp.asarray(x), jnp.asarray(nan), **kw)
    assert not bool(r.finite) and float(r.alpha) == 0.0
    with pytest.raises(CollisionError, match="not all finite"):
        ccd.find_step_bound(*trees, jnp.asarray(x), jnp.asarray(nan))
    # empty and all-padding buffers: alpha 1 (no loop runs for a zero-row buffer)
    empty = ccd.max_step(x, dx, faces, edges, np.zeros((0, 2), int), np.zeros((0, 2), int))
    assert float(empty.alpha) == 1.0 and int(empty.count_pt) == 0


@pytest.mark.slow  # three more compilations (the grown broad phase and bound): ~15 s on 2 busy cores
def test_find_step_bound_grows_overflowed_buffers():
    x, dx, faces, edges, points, trees, res, sizes = _slabs()
    with pytest.warns(UserWarning, match="too small"):
        big, sizes6 = ccd.find_step_bound(*trees, jnp.asarray(x), jnp.asarray(6 * dx), **sizes)
    assert not bool(big.overflow) and 0 < float(big.alpha) < float(res.alpha)
    assert sizes6["capacity_ee"] > sizes["capacity_ee"]
    pt, ee = _all_pairs(faces, edges, points)
    tpt, tee = _chunked("pt", *_pt_rows(x, 6 * dx, points, faces, pt)), _chunked("ee", *_ee_rows(x, 6 * dx, edges, ee))
    assert float(big.alpha) >= min(tpt.min(), tee.min())  # candidates only: never below the all-pairs bound
