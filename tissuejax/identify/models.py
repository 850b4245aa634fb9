r"""The mass-spring thigh and FEM forward models of parameter identification (the interface they
implement, :class:`~tissuejax.identify.base.Model`, and the helpers they share with the LEM
model live in :mod:`.base`; :mod:`.registry` looks them up by name).

Each predicts a recording's static force–depth curves F_e (S, n_d) [N] from equilibrium solves
at the depth grid (``solvers.static.equilibrium`` in a ``lax.scan``, implicit-function
derivatives), and the mass-spring network also its probe-level damping C (S, n_d) [N·s/m].
"""

from __future__ import annotations

import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from .. import terms, tools
from ..models import fem, springs
from .recording import Recording
from ..solvers import static
from ..solvers import system as S
from ..solvers.newton import NewtonOptions
from . import geometry as G
from .base import Model, ModelError, Param, depth_grids, max_time_span, prony_params, site_moduli_dependence, thigh_args, to_physical, to_unconstrained

__all__ = ["Param", "Model", "MassSpringThigh", "FEMModel", "ModelError", "to_physical", "to_unconstrained"]


def _static_path(system, opts, params_at, x0, depths, start=None):
    """Equilibria at increasing depths → (X (n,N,3), converged (n,), f_ref (n,) [N]).

    Cold (``start`` None, or ``start`` = (…, …, cold) with the traced flag cold true):
    continuation from ``x0``, each depth starting from the linear extrapolation of the two
    previous equilibria.  Warm (``start`` = (X₀ (n,N,3), f_ref (n,), cold false)): each depth
    starts from X₀[j] with the cold solve's force scale f_ref[j], so it stops at the same
    residual tolerance (``newton.minimize``).  One compiled path serves both through the flag."""
    if start is None:
        X0, fr0, cold = jnp.zeros((depths.shape[0],) + x0.shape, x0.dtype), jnp.zeros(depths.shape, x0.dtype), True
    else:
        X0, fr0, cold = start

    def step(carry, a):
        x, xp = carry
        dep, xs, f = a
        xi = jnp.where(cold, 2.0 * x - xp, xs)
        xn, info = static.equilibrium(system, params_at(dep), xi, options=opts, f_ref=jnp.where(cold, 0.0, f))
        return (xn, x), (xn, info.converged, info.f_ref)

    _, (X, ok, fr) = jax.lax.scan(step, (x0, x0), (depths, X0, fr0))
    return X, ok, fr


def _initial_stiffness(rec: Recording) -> float:
    """Secant stiffness F/δ [N/m] at the deepest point of the loading curves (mean over sites)."""
    ks = []
    for s in rec.sites:
        for t in s.trials:
            i = int(np.argmax(t.displacement))
            if t.displacement[i] > 0:
                ks.append(max(float(t.normal_force(s.direction)[i]), 1e-6) / float(t.displacement[i]))
    return float(np.median(ks)) if ks else 100.0


# ------------------------------------------------------------------------------------------
def _tether_energy(x, body, p):
    """E = ½ Σ_i k_i |P_i (x_i − X_i)|² [J], P_i = I − n_i n_iᵀ (tangential projector)."""
    u = x - body["X"]
    ut = jnp.einsum("nij,nj->ni", body["P"], u)
    return 0.5 * jnp.sum(p["k"] * jnp.sum(ut * u, axis=-1))


def _tether_hessian(x, body, p, project):
    return p["k"][:, None, None] * body["P"]


def tether_term(name: str, X: np.ndarray, normals: np.ndarray):
    """Tangential tether of every node to its rest position (a shear stiffness of the volume
    layer): params ``{"k": (N,) N/m}``; Hessian blocks k_i P_i."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    body = {"X": jnp.asarray(X), "P": jnp.asarray(P)}
    return terms.Term(name, _tether_energy, body, hessian=_tether_hessian, conn=np.arange(X.shape[0])[:, None])


class MassSpringThigh(Model):
    r"""The seed's two-layer thigh network (SPEC §2.4) pressed by the recorded probe.

    Surface layer: linear springs (k_s [N/m], dampers c_s [N·s/m], uniform) on the edges of a
    structured cylinder surface of the thigh.  Volume layer: one nonlinear spring per surface
    node to a fixed anchor on the femur (rest length = soft-tissue thickness), law
    ``hyperbolic`` g(Δ) = k_v Δ/(1 − |Δ|/Δ_max) with k_v [N/m] and Δ_max [m] given at the sites and
    interpolated linearly in angle around the thigh axis to every node, dampers c_v [N·s/m]
    (uniform).  The volume layer also resists shear: each node is tethered tangentially to its
    rest position with stiffness ``shear_ratio`` · k_v (without it a compressed radial spring has
    a negative transverse stiffness −|t|/l and the surface nodes slip sideways off the probe).
    The probe is a rigid tool with penalty contact on every surface node.

    Each site is solved on the patch |θ − θ_site| ≤ ``half_angle``, |z − z_site| ≤
    ``half_length`` of the surface (its rim held: the membrane continues beyond it), all sites in
    one ``lax.map`` (same patch rotated; each site's nodes take the parameter field at their
    absolute angles).  Node spacing must stay below the probe width (node-based contact).

    Statics give F_e(δ) per site.  Damping enters to first order: with the quasi-static nodal
    velocities v = w δ̇, w = ∂x*/∂δ (finite differences between consecutive equilibria), the
    dissipated power v·C v equals the probe's damping force times δ̇, so
    C(δ) = Σ_surface c_s (u·(w_i − w_j))² + Σ_volume c_v (u·w_i)² and F = F_e(δ) + C(δ) δ̇ — the
    slow-probe limit of the implicit-Euler model (probe time scales ≫ c/k)."""

    name = "mass-spring"
    viscosity = "damping"
    # sites one after the other (lax.map): under vmap every site's Newton and CG loops (and the
    # Jacobian's tangent solves) run in lock-step to the slowest site; measured 20-25 % faster
    site_batching = "map"

    def __init__(
        self,
        rec: Recording,
        *,
        n_theta: int = 20,
        n_z: int = 16,
        half_angle: float = np.deg2rad(27.0),
        half_length: float = 0.04,
        n_depths: int = 12,
        contact_stiffness: float = 1e8,
        contact_eps: float = 2e-4,
        law: str = "hyperbolic",
        shear_ratio: float = 100.0,
        linear: str = "cg",
    ):
        a = thigh_args(rec, self.name)
        if rec.protocol != "indentation":
            raise ModelError("the mass-spring thigh model fits indentation recordings (protocol 'indentation')")
        self.rec = rec
        R, Rb = a["outer_radius"], a["bone_radius"]
        self.thickness = R - Rb
        surf = G.cylinder_patch(R, half_angle, half_length, n_theta, n_z)
        self.surface = surf
        sb, vb = springs.thigh_network(surf, thickness=self.thickness, volume_law=law)
        self.sb, self.vb = sb, vb
        N = surf.nodes.shape[0]
        S_ = len(rec.sites)
        self.site_angles = np.array([G.site_angle(s.contact_point) for s in rec.sites])
        node_angles = np.arctan2(surf.nodes[:, 1], surf.nodes[:, 0])
        self.W = jnp.asarray(np.stack([G.angle_weights(node_angles + self.site_angles[k], self.site_angles) for k in range(S_)]))  # (S, N, S)
        w = tools.surface_node_areas(surf)
        j, k = np.divmod(np.arange(N), n_z + 1)
        rim = (j == 0) | (j == n_theta) | (k == 0) | (k == n_z)
        radial = surf.nodes.copy()
        radial[:, 2] = 0.0
        self.shear_ratio = float(shear_ratio)
        self.system = S.make_system(
            [terms.spring_term("surface", sb), terms.spring_term("volume", vb), tether_term("shear", surf.nodes, radial), terms.tool_term("probe", np.arange(N), N, w)],
            np.full(N, 1e-3),
            rim,
        )
        # exact tangent (no PSD projection branch): the tethers keep it positive definite here
        self.opts = NewtonOptions(linear=linear, precond="block_jacobi", rtol=1e-8, atol=1e-12, max_iter=30, lin_rtol=1e-8, project=False, tangent_rtol=1e-9)
        self.contact = {"stiffness": jnp.asarray(contact_stiffness), "eps": jnp.asarray(contact_eps)}
        self.grid = depth_grids(rec, n_depths)
        poses = []
        for s_, site in enumerate(rec.sites):
            Rm = G.rotation_z(-self.site_angles[s_])
            cp = Rm @ np.asarray(site.contact_point, float)
            cp[2] = 0.0
            poses.append((cp, Rm @ np.asarray(site.direction, float), Rm @ np.asarray(site.axis, float)))
        self.poses = tuple(tuple(jnp.asarray(v) for v in q) for q in poses)
        self.X = jnp.asarray(surf.nodes)
        self.weights = jnp.asarray(w)
        # start values: k_v from the secant stiffness shared over the nodes under the probe
        spacing = (2 * half_angle * R / n_theta) * (2 * half_length / n_z)
        foot = (rec.probe.width * rec.probe.length) if rec.probe.kind == "echographic" else (math.pi * (rec.probe.radius or 0.01) ** 2)
        n_c = max(foot / spacing, 1.0)
        k0 = _initial_stiffness(rec)
        kv0 = max(k0 / n_c / 2.0, 1.0)
        dmax_obs = float(self.grid.max())
        lo = 1.02 * dmax_obs
        hi = 0.98 * self.thickness
        if not lo < hi:
            raise ModelError(f"the deepest recorded displacement ({dmax_obs * 1e3:.1f} mm) is beyond the soft-tissue thickness ({self.thickness * 1e3:.1f} mm)")
        ps = [
            Param("k_s", "N/m", kv0, doc="surface (skin) spring stiffness, uniform", scale=True),
            Param("c_s", "N*s/m", 0.05, doc="surface spring damping, uniform", scale=True),
            Param("c_v", "N*s/m", 0.05, doc="volume spring damping, uniform", scale=True),
        ]
        for site in rec.sites:
            ps.append(Param(f"k_v[{site.name}]", "N/m", kv0, group="k_v", doc=f"volume spring stiffness at {site.name}", scale=True))
        for site in rec.sites:
            ps.append(Param(f"dmax[{site.name}]", "m", float(np.sqrt(lo * hi)), lo, hi, "logbounded", group="dmax", doc=f"hyperbolic limit Δ_max at {site.name}"))
        self.params = tuple(ps)
        self.n_solves_per_call = S_ * (n_depths - 1)
        self._settings = dict(
            n_theta=n_theta,
            n_z=n_z,
            half_angle_deg=float(np.rad2deg(half_angle)),
            half_length=half_length,
            shear_ratio=shear_ratio,
            n_depths=n_depths,
            contact_stiffness=contact_stiffness,
            contact_eps=contact_eps,
            law=law,
            nodes=N,
            springs=int(sb.n_springs + vb.n_springs),
        )

    def settings(self) -> dict:
        return {**super().settings(), **self._settings}

    def site_dependence(self) -> np.ndarray:
        """Site s depends on the uniform k_s, c_s, c_v and on k_v, Δ_max of the sites whose
        interpolation weights reach its patch (its neighbours around the thigh)."""
        reach = np.asarray(self.W).max(axis=1) > 0  # (S, S): site k's value reaches site s's patch
        S_ = reach.shape[0]
        return np.concatenate([np.ones((S_, 3), bool), reach, reach], axis=1)

    def site_fields(self, p):
        """Per-site nodal (k_v, Δ_max) fields (S, N) from the site values."""
        kv = jnp.stack([p[f"k_v[{s.name}]"] for s in self.rec.sites])
        dm = jnp.stack([p[f"dmax[{s.name}]"] for s in self.rec.sites])
        return self.W @ kv, self.W @ dm

    def _damping(self, X, depths, p):
        """C at each grid depth from consecutive equilibria (class docstring)."""
        dX = (X[1:] - X[:-1]) / (depths[1:] - depths[:-1])[:, None, None]  # (n−1, N, 3)
        Xm = 0.5 * (X[1:] + X[:-1])
        i0, i1 = self.sb.pairs[:, 0], self.sb.pairs[:, 1]
        anchors = self.vb.anchors

        def c_of(w, x):
            d = x[i0] - x[i1]
            u = d / jnp.sqrt(jnp.sum(d * d, -1) + 1e-30)[:, None]
            cs = jnp.sum(jnp.sum(u * (w[i0] - w[i1]), -1) ** 2)
            dv = x - anchors.astype(x.dtype)
            uv = dv / jnp.sqrt(jnp.sum(dv * dv, -1) + 1e-30)[:, None]
            cv = jnp.sum(jnp.sum(uv * w, -1) ** 2)
            return p["c_s"] * cs + p["c_v"] * cv

        Cm = jax.vmap(c_of)(dX, Xm)
        return jnp.concatenate([Cm[:1], Cm])

    warm_start = True

    def curves(self, p):
        return self.curves_state(p)[0]

    def curves_state(self, p, start=None):
        kvf, dmf = self.site_fields(p)
        nodes = jnp.arange(self.X.shape[0])
        cp = jnp.stack([q[0] for q in self.poses])
        dd = jnp.stack([q[1] for q in self.poses])
        ax = jnp.stack([q[2] for q in self.poses])
        grid = jnp.asarray(self.grid)
        ns, nv = self.sb.n_springs, self.vb.n_springs
        surf = {"k": jnp.ones((ns,)) * p["k_s"], "c": jnp.zeros((ns,))}

        def one_site(kv, dm, cp, d, a, depths, st):
            vol = {"k": kv, "dmax": dm, "c": jnp.zeros((nv,))}

            def params_at(dep):
                tool = G.probe_tool(self.rec.probe, cp, d, a, dep)
                return {"surface": surf, "volume": vol, "shear": {"k": self.shear_ratio * kv}, "probe": {"tool": tool, **self.contact}}

            X, ok, fr = _static_path(self.system, self.opts, params_at, self.X, depths[1:], st)
            tl = jax.vmap(lambda dep: G.probe_tool(self.rec.probe, cp, d, a, dep))(depths[1:])
            F = jax.vmap(lambda x, t: -tools.reaction_force(x, t, {"tool": t, **self.contact}, nodes=nodes, weights=self.weights) @ d)(X, tl)
            Xall = jnp.concatenate([self.X[None], X])
            return (jnp.concatenate([jnp.zeros((1,), F.dtype), F]), self._damping(Xall, depths, p)), (X, fr, ok)

        args = (kvf, dmf, cp, dd, ax, grid, None if start is None else (start[0], start[1], jnp.broadcast_to(start[2], (grid.shape[0],))))
        if self.site_batching == "map":  # one site after the other: no lock-step of the sites' Newton/CG loops
            return jax.lax.map(lambda a: one_site(*a), args)
        return jax.vmap(one_site)(*args)


# ------------------------------------------------------------------------------------------
class FEMModel(Model):
    r"""Tetrahedral FEM (any law of :mod:`tissuejax.models.fem`, default stable neo-Hookean) with
    Young's moduli per region (``tissue``/``skin`` for a thigh) — homogeneous or, with
    ``E_mode="sites"``, a tissue modulus at every site interpolated in angle around the thigh —
    Poisson's ratio fixed (``nu``) or fitted (``fit_nu``), and a Prony QLV with ``prony`` terms
    (default 2 when the recording has more than one probe speed, else 0).

    Discretisation by protocol and specimen:

    * indentation of a ``thigh``: the graded sector of :func:`~tissuejax.identify.geometry.thigh_sector`
      around every site (rigid femur and clamped cut faces fixed), the probe at the site's
      recorded pose rotated into the sector frame; all sites in one ``vmap``;
    * indentation of any other specimen: the specimen mesh, fixed on ``fixed_set`` (default:
      ``bone_surface``/``bone``, ``zmin`` or ``bottom``, whichever the mesh has);
    * ``platen_compression``: the specimen between two platens along the pressing direction
      (±z): bottom face held, top face displaced by δ; ``friction = "frictionless"`` (default; faces
      slide freely, rigid motions pinned; the deformation is homogeneous, so a coarse mesh of a
      cylinder specimen is used, ``mesh_args`` overrides it) or ``"bonded"``.  The force is the
      platen reaction.

    Expert options: ``mesh`` (a :class:`~tissuejax.mesh.Mesh` instead of the specimen),
    ``fixed_mask`` (N,3) Dirichlet mask (e.g. symmetry rollers), ``contact_nodes`` /
    ``contact_weights`` (candidates and area weights), ``force_scale`` (e.g. 4 for a quarter
    model), ``contact_kinematics`` (``"finite"``: the gap at the current positions, the physical
    default; ``"linear"``: linear contact theory, the gap at the reference positions moved along
    the probe axis — the assumption of Hertz/Sneddon, for fits to such closed forms; see
    :func:`tissuejax.terms.tool_term`)."""

    name = "fem"

    def __init__(
        self,
        rec: Recording,
        *,
        law: str = "stable_neohookean",
        E_mode: str = "homogeneous",
        nu: float = 0.45,
        fit_nu: bool = False,
        prony: int | None = None,
        n_depths: int = 12,
        mesh=None,
        sector: Mapping | None = None,
        contact_stiffness: float = 1e8,
        contact_eps: float = 2e-4,
        friction: str = "frictionless",
        fixed_set: str | None = None,
        E_init: float | None = None,
        rho: float = 1050.0,
        mesh_args: Mapping | None = None,
        fixed_mask=None,
        contact_nodes=None,
        contact_weights=None,
        force_scale: float = 1.0,
        project: bool | str = False,
        contact_kinematics: str = "finite",
    ):
        if law not in fem.LAWS:
            raise ModelError(f"unknown FEM law {law!r}; use one of {list(fem.LAWS)}")
        if E_mode not in ("homogeneous", "sites"):
            raise ModelError(f"E_mode must be 'homogeneous' or 'sites', got {E_mode!r}")
        if friction not in ("frictionless", "bonded"):
            raise ModelError(f"friction must be 'frictionless' or 'bonded', got {friction!r}")
        if contact_kinematics not in ("finite", "linear"):
            raise ModelError(f"contact_kinematics must be 'finite' (gap at the current positions) or 'linear' (linear contact theory), got {contact_kinematics!r}")
        self.contact_kinematics = contact_kinematics
        self.rec, self.law, self.E_mode = rec, law, E_mode
        speeds = {t.label for s in rec.sites for t in s.trials}
        if prony is None:
            prony = 2 if len(speeds) > 1 else 0
        self.n_prony = int(prony)
        self.viscosity = "qlv" if self.n_prony > 0 else "none"
        self.grid = depth_grids(rec, n_depths)
        self.contact = {"stiffness": jnp.asarray(contact_stiffness), "eps": jnp.asarray(contact_eps)}
        self.mode = "platen" if rec.protocol == "platen_compression" else ("sector" if rec.specimen.generator == "thigh" and mesh is None else "mesh")
        # exact tangents (project=False) keep the compiled solve small (the PSD projection of
        # the element Hessians is a large kernel); project="auto" is an option for hard contact
        self.opts = NewtonOptions(linear="direct", rtol=1e-8, atol=1e-12, max_iter=40, project=project)
        if self.mode == "sector":
            a = thigh_args(rec, self.name)
            sec = dict(bone_radius=a["bone_radius"], outer_radius=a["outer_radius"], skin_thickness=a["skin_thickness"], n_r=5, n_theta=12, n_z=10)
            sec.update(dict(sector or {}))
            self.mesh = G.thigh_sector(**sec)
        elif mesh is not None:
            self.mesh = mesh
        elif rec.specimen.generator is not None and (mesh_args or (self.mode == "platen" and friction == "frictionless")):
            # frictionless platens deform the specimen homogeneously: a coarse mesh is exact
            extra = dict(mesh_args or ({"n_xy": 4, "n_z": 2} if rec.specimen.generator == "cylinder" else {}))
            from .recording import Specimen

            self.mesh = Specimen(generator=rec.specimen.generator, args={**dict(rec.specimen.args), **extra}).build(rec.base_dir)
        else:
            self.mesh = rec.specimen.build(rec.base_dir)
        m = self.mesh
        self.body = fem.make_body(m, law)
        self.region_ids = {name: k for k, name in enumerate(m.region_names)}
        present = sorted(set(np.unique(m.regions).tolist()))
        self.regions = [m.region_names[k] for k in present if m.region_names[k] != "bone"]
        X = m.nodes
        N = m.n_nodes
        mass = np.asarray(fem.lumped_mass(self.body, jnp.full((m.n_tets,), rho)))
        fixed = np.zeros((N, 3), bool)
        term_list = [terms.fem_term("body", self.body)]
        if self.mode == "platen":
            d = np.asarray(rec.sites[0].direction, float)
            if abs(abs(d[2]) - 1.0) > 1e-9:
                raise ModelError("platen compression is modelled with the platens normal to z; give direction [0, 0, -1] (platen moving down) or [0, 0, 1]")
            zs = X[:, 2]
            top = np.nonzero(np.isclose(zs, zs.max() if d[2] < 0 else zs.min()))[0]
            bot = np.nonzero(np.isclose(zs, zs.min() if d[2] < 0 else zs.max()))[0]
            if friction == "bonded":
                fixed[top] = True
                fixed[bot] = True
            else:
                fixed[top, 2] = True
                fixed[bot, 2] = True
                # pin rigid in-plane motion: the bottom node nearest the axis (x, y) and the
                # y-component of the bottom node farthest along x
                c = bot[np.argmin(np.hypot(X[bot, 0], X[bot, 1]))]
                fixed[c, :2] = True
                far = bot[np.argmax(X[bot, 0])]
                fixed[far, 1] = True
            self.top = top
            self.d = d
        else:
            if self.mode == "sector" or fixed_mask is not None:
                fs = "fixed"
            else:
                fs = fixed_set or next((k for k in ("bone_surface", "bone", "zmin", "bottom", "fixed") if k in m.node_sets), None)
                if fs is None or fs not in m.node_sets:
                    raise ModelError(f"FEM indentation needs a fixed node set; the mesh has {sorted(m.node_sets)}; pass fixed_set=NAME")
            if fixed_mask is not None:  # e.g. symmetry rollers of a quarter model
                fixed = np.asarray(fixed_mask, bool).reshape(N, 3).copy()
            else:
                fixed[m.node_sets[fs]] = True
            if contact_nodes is not None:
                cand = np.asarray(contact_nodes)
                w = np.ones(cand.size) if contact_weights is None else np.asarray(contact_weights, float)
            elif self.mode == "sector":
                cand, w = G.outer_surface_areas(m)
            else:
                cand = m.surface_nodes
                w = tools.surface_node_areas(m)[cand]
            self.cand, self.w = jnp.asarray(cand), jnp.asarray(w)
            probe_term = terms.tool_term("probe", cand, N, w, reference=X if contact_kinematics == "linear" else None)
            self.probe_body = probe_term.body
            term_list.append(probe_term)
        self.system = S.make_system(term_list, mass, fixed)
        self.X = jnp.asarray(X)
        self.rho = rho
        self.force_scale = float(force_scale)
        # per-site frames (sector mode): rotate each site into the sector frame (site at angle 0, z = 0)
        S_ = len(rec.sites)
        self.site_angles = np.array([G.site_angle(s.contact_point) for s in rec.sites]) if rec.protocol == "indentation" else np.zeros(S_)
        poses = []
        for s, site in zip(range(S_), rec.sites):
            cp, d, ax = (np.asarray(v, float) for v in (site.contact_point, site.direction, site.axis))
            if self.mode == "sector":
                Rm = G.rotation_z(-self.site_angles[s])
                cp = Rm @ cp
                cp[2] = 0.0
                d, ax = Rm @ d, Rm @ ax
            poses.append((cp, d, ax))
        self.poses = tuple(tuple(jnp.asarray(v) for v in q) for q in poses)
        # start values
        k0 = _initial_stiffness(rec)
        if E_init is None:
            if self.mode == "platen":
                a_ = dict(rec.specimen.args)
                area = math.pi * a_.get("radius", 0.025) ** 2
                h = a_.get("height", 0.03)
                E_init = k0 * h / area
            else:
                pr = rec.probe
                a = 0.5 * pr.width if pr.kind == "echographic" else (pr.radius or 0.01)
                E_init = k0 / (2.0 * a) * (1 - nu**2) * (0.5 if pr.kind == "echographic" else 1.0)
            E_init = float(min(max(E_init, 100.0), 1e7))
        ps: list[Param] = []
        tissue_like = [r for r in self.regions if r != "skin"]
        for r in tissue_like:
            if E_mode == "sites" and self.mode == "sector" and r == "tissue":
                for site in rec.sites:
                    ps.append(Param(f"E_tissue[{site.name}]", "Pa", E_init, group="E_tissue", doc=f"soft-tissue Young's modulus at {site.name}", scale=True))
            else:
                ps.append(Param(f"E_{r}", "Pa", E_init, doc=f"Young's modulus of region {r}", scale=True))
        if "skin" in self.regions:
            ps.append(Param("E_skin", "Pa", 3.0 * E_init, doc="skin Young's modulus", scale=True))
        if fit_nu:
            ps.append(Param("nu", "1", nu, 0.0, 0.4999, "bounded", doc="Poisson's ratio"))
        self.nu_fixed = None if fit_nu else nu
        ps += prony_params(self.n_prony, max_time_span(rec))
        self.params = tuple(ps)
        # element → site-angle interpolation for E_mode = "sites"
        if self.mode == "sector":
            cent = m.nodes[m.tets].mean(axis=1)
            el_angle = np.arctan2(cent[:, 1], cent[:, 0])
            self.W_el = jnp.asarray(np.stack([G.angle_weights(el_angle + self.site_angles[s], self.site_angles) for s in range(S_)]))  # (S, T, S)
        self.reg = jnp.asarray(m.regions)
        self.n_solves_per_call = S_ * (n_depths - 1)
        self._settings = dict(
            law=law,
            E_mode=E_mode,
            nu=nu,
            fit_nu=fit_nu,
            prony=self.n_prony,
            n_depths=n_depths,
            mode=self.mode,
            nodes=int(N),
            tets=int(m.n_tets),
            friction=friction if self.mode == "platen" else None,
            contact_stiffness=contact_stiffness,
            contact_kinematics=contact_kinematics,
            sector=dict(sector or {}) if self.mode == "sector" else None,
        )

    def settings(self) -> dict:
        return {**super().settings(), **self._settings}

    def element_E(self, p, s: int | None = None):
        """Young's modulus per element (T,) [Pa] for site ``s`` (sector mode) or the mesh."""
        E = jnp.zeros(self.reg.shape, dtype=jnp.float64)
        for r in self.regions:
            k = self.region_ids[r]
            if r == "tissue" and self.E_mode == "sites" and self.mode == "sector":
                sites = jnp.stack([p[f"E_tissue[{q.name}]"] for q in self.rec.sites])
                val = self.W_el[s] @ sites
            else:
                val = p[f"E_{r}"]
            E = jnp.where(self.reg == k, val, E)
        return E

    def fem_params(self, E, nu):
        mu = E / (2.0 * (1.0 + nu))
        lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
        return fem.FEMParams(mu=mu, lam=lam, rho=jnp.full(E.shape, self.rho))

    @property
    def warm_start(self) -> bool:
        """Indentation modes return their equilibria (:meth:`curves_state`); platens do not."""
        return self.mode != "platen"

    def site_dependence(self) -> np.ndarray | None:
        """E_mode "sites": site s depends on the site moduli whose angular interpolation reaches
        an element of its sector, and on every other parameter."""
        if not (self.E_mode == "sites" and self.mode == "sector"):
            return None
        return site_moduli_dependence(self.W_el, self.params, self.rec)

    def curves_state(self, p, start=None):
        if self.mode == "platen":
            raise NotImplementedError("the platen mode has no warm start (warm_start is False)")
        return self._curves(p, start)

    def curves(self, p):
        if self.mode == "platen":
            return self._curves(p, None)
        return self._curves(p, None)[0]

    def _curves(self, p, start):
        nu = p["nu"] if self.nu_fixed is None else self.nu_fixed
        grid = jnp.asarray(self.grid)
        S_ = len(self.rec.sites)
        if self.mode == "platen":
            fp = self.fem_params(self.element_E(p), nu)
            d = jnp.asarray(self.d)
            top = jnp.asarray(self.top)
            fixed = self.system.fixed
            depths = grid[0, 1:]

            def step(carry, dep):
                x, xp = carry
                xf = self.X + jnp.zeros_like(self.X).at[top].set(dep * d)
                xn, info = static.equilibrium(self.system, {"body": fp}, jnp.where(fixed, xf, 2.0 * x - xp), xf, options=self.opts)
                g = jax.grad(lambda y: fem.energy(y, self.body, fp))(xn)
                return (xn, x), jnp.sum(g[top] @ d)

            _, F = jax.lax.scan(step, (self.X, self.X), depths)
            curve = jnp.concatenate([jnp.zeros((1,), F.dtype), F])
            return jnp.broadcast_to(curve, (S_, curve.shape[0])), None
        cp = jnp.stack([q[0] for q in self.poses])
        dd = jnp.stack([q[1] for q in self.poses])
        ax = jnp.stack([q[2] for q in self.poses])
        if self.mode == "sector":
            Es = jnp.stack([self.element_E(p, s) for s in range(S_)])
        else:
            Es = jnp.stack([self.element_E(p)] * S_)

        def one_site(E, cp, d, a, depths, st):
            fp = self.fem_params(E, nu)

            lin = {"axis": d} if self.contact_kinematics == "linear" else {}

            def params_at(dep):
                return {"body": fp, "probe": {"tool": G.probe_tool(self.rec.probe, cp, d, a, dep), **self.contact, **lin}}

            X, ok, fr = _static_path(self.system, self.opts, params_at, self.X, depths[1:], st)
            tl = jax.vmap(lambda dep: G.probe_tool(self.rec.probe, cp, d, a, dep))(depths[1:])

            def force(x, t):  # the reaction at the gap positions (linear kinematics maps x)
                tp = {"tool": t, **self.contact, **lin}
                return -tools.reaction_force(terms.contact_positions(x, self.probe_body, tp), t, tp, nodes=self.cand, weights=self.w) @ d

            F = jax.vmap(force)(X, tl)
            return self.force_scale * jnp.concatenate([jnp.zeros((1,), F.dtype), F]), (X, fr, ok)

        Fe, state = jax.vmap(one_site)(Es, cp, dd, ax, grid, None if start is None else (start[0], start[1], jnp.broadcast_to(start[2], (grid.shape[0],))))
        return (Fe, None), state
