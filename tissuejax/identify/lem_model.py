r"""The Long Element Method as an identification model: fit LEM elasticities E [Pa] and the
surface-tension coefficient k_T [N/m] (SPEC §4) to a recording.

Forward model.  For every site and depth δ of the depth grid the static LEM equilibrium
(:func:`tissuejax.lem.solve`: Pascal's single pressure ΔP, volume conservation Σ A_i ΔL_i = 0,
tension springs k_T between neighbouring elements, frictionless tool contact on the free ends
by an active set) is solved with the probe pressed δ along the recorded direction, and the
predicted normal force is the reaction on the probe,

    F_e(δ) = −d · F_tool(δ) ,     F_tool = Σ_{i∈C} F_c,i u_i                                  [N]

(d the unit pressing direction, F_c,i ≥ 0 the contact forces, u_i the outward element axes).
K_s = diag(A_i E_i / L_i) + L_T(k_T) is factored once per site and call (dense Cholesky of each
(family, side) block on ``stop_gradient`` parameters) and reused for all depths.  Derivatives
with respect to E and k_T come from the LEM solve's own ``custom_jvp`` (the implicit-function
tangent of the fixed-active-set saddle system, K ẋ − a Ṗ − E_C λ̇ = −K̇ ΔL, reusing the
factor); reverse mode is its transpose.  No iteration is unrolled: the contact active set is
held at its converged value (``stop_gradient``), so ``jax.jacfwd`` (Levenberg–Marquardt) and
``jax.grad`` (Adam / L-BFGS) give the exact derivatives of the converged contact state.

Bodies (all elements anchored on the support opposite the free surface the probe presses):

* indentation of a ``thigh`` (``mode = "sector"``): one closed surface of the soft-tissue sector
  |θ| ≤ Θ, |z| ≤ Z between the femur (r = bone_radius) and the skin (r = outer_radius), in the
  frame where the site lies at θ = 0 and the probe presses along −x.  One family of long
  elements along x, anchored (``lem.build(mode="anchored", support="-x")``) on the femur and on
  the clamped cut faces θ = ±Θ, free ends on the skin.  Every site uses the same body; each
  site's elements take E at their absolute angle (midpoint angle + site angle).  The 2 mm
  skin layer is not a separate region: in the LEM the skin membrane *is* the surface tension.
* indentation of any other specimen (``mode = "mesh"``): the boundary of the specimen mesh;
  the pressing direction must be a coordinate axis ±e_d (the same for every site); family d is
  anchored on the side the probe pushes toward (``support``), further families (option
  ``families``) are two-ended.
* ``platen_compression`` (``mode = "platen"``): the specimen between platens normal to z; all
  three families (z anchored on the fixed platen, x and y two-ended so that the sides can
  bulge: with one family an incompressible body between platens cannot deform); the moving
  platen is a :class:`~tissuejax.tools.Plane`.

Probes as LEM contact tools (:mod:`tissuejax.lem.contact` has no capsule): ``sphere`` →
:class:`~tissuejax.tools.Sphere`; ``flat_punch`` → :class:`~tissuejax.tools.FlatPunch`;
``echographic`` (a rounded rectangle width × length) → a :class:`~tissuejax.tools.BoxPunch`
with the same rectangular face (the rounded edges are not modelled: the contact footprint is
the full rectangle from first touch on); ``platen`` → :class:`~tissuejax.tools.Plane`.

Parameters: ``E_mode = "homogeneous"`` (one ``E_tissue`` for a thigh, ``E`` otherwise),
``"sites"`` (thigh: ``E_tissue[site]`` at every site, interpolated periodically and linearly
in angle to every element by :func:`~tissuejax.identify.geometry.angle_weights`, like the FEM
model's sites mode) or ``"regions"`` (``E_<region>`` per region of the specimen mesh; an
element takes the region of the tetrahedron that contains its midpoint); ``tension`` k_T [N/m]
(uniform over all tension springs; ``fit_tension=False`` holds it at its start value).

Rate effects.  The LEM is static and elastic: it cannot relax or depend on the probe speed.
With ``prony`` > 0 (default 2 when the recording has several speeds, else 0) the elastic curve
F_e(δ(t)) is passed through a Prony-series QLV, F = ∫ G(t − s) dF_e/ds ds, exactly as for the FEM
model (:mod:`tissuejax.identify.viscous`): the viscous part is that phenomenological layer, not
LEM physics.  With ``prony = 0`` the static curve is compared with every sample (give the
loading branch or a quasi-static recording).

The LEM is a small-deformation model (SPEC §4.1: the factor is not updated with the shape), so
for deep indentation relative to the element lengths it is an effective linear model; F_e(δ)
is piecewise linear in δ between changes of the contact set.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import tools
from ..lem.contact import ray_interval_jit
from .recording import Recording
from . import geometry as G
from .base import Model, ModelError, Param, depth_grids, max_time_span, prony_params, site_moduli_dependence, thigh_args

__all__ = ["LEMModel", "lem_tool"]

E_MODES = ("homogeneous", "sites", "regions")
BETA = 0.5  # default k_T = β E s (SPEC §11)


def lem_tool(probe, contact_point, direction, axis, depth, thickness):
    """The LEM contact tool of ``probe`` pressed ``depth`` [m] along the unit ``direction`` from
    the pose where it touches ``contact_point`` (jnp arrays, differentiable).

    The tools of :func:`~tissuejax.identify.geometry.probe_tool` (sphere: centre p + (δ − R) d,
    radius R; flat punch: face centre p + δ d, face normal d, radius R, height ``thickness``;
    platen: the plane through p + δ d with normal d), except the echographic probe: a box with
    the probe face (width W across, length L along ``axis``) at p + δ d, extending ``thickness``
    outward (axes rows d, a, d × a; half extents T/2, L/2, W/2).  ``thickness`` [m] must exceed
    the deepest penetration of a free end (an end that passes through a thin tool is missed,
    :mod:`tissuejax.lem.contact`)."""
    p, d, a = contact_point, direction, axis
    dt = p.dtype
    if probe.kind in ("sphere", "flat_punch", "platen"):
        return G.probe_tool(probe, p, d, a, depth, height=thickness)
    if probe.kind == "echographic":
        a = a - jnp.dot(a, d) * d
        a = a / jnp.linalg.norm(a)
        axes = jnp.stack([d, a, jnp.cross(d, a)])
        half = jnp.stack([jnp.asarray(0.5 * thickness, dt), jnp.asarray(0.5 * probe.length, dt), jnp.asarray(0.5 * probe.width, dt)])
        return tools.BoxPunch(p + depth * d - 0.5 * thickness * d, axes, half)
    raise ModelError(f"the LEM model has no contact tool for probe kind {probe.kind!r}")


def _point_regions(mesh, points: np.ndarray) -> np.ndarray:
    """Region tag of the tetrahedron containing each point (n,3) (nearest centroid if none)."""
    from scipy.spatial import cKDTree

    X, T = mesh.nodes, mesh.tets
    cent = X[T].mean(axis=1)
    k = int(min(32, T.shape[0]))
    _, idx = cKDTree(cent).query(points, k=k)
    idx = idx.reshape(points.shape[0], k)
    out = np.asarray(mesh.regions)[idx[:, 0]].copy()
    found = np.zeros(points.shape[0], bool)
    for j in range(k):
        t = T[idx[:, j]]
        x0 = X[t[:, 0]]
        Dm = np.stack([X[t[:, 1]] - x0, X[t[:, 2]] - x0, X[t[:, 3]] - x0], axis=2)
        lam = np.linalg.solve(Dm, (points - x0)[:, :, None])[:, :, 0]
        inside = np.all(lam >= -1e-9, axis=1) & (lam.sum(1) <= 1 + 1e-9) & ~found
        out[inside] = np.asarray(mesh.regions)[idx[inside, j]]
        found |= inside
    return out


def _axis_of(direction, what: str) -> tuple[int, int]:
    """(axis, sign) of a unit direction that is a coordinate axis (ModelError otherwise)."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    k = int(np.argmax(np.abs(d)))
    if abs(abs(d[k]) - 1.0) > 1e-6:
        raise ModelError(
            f"{what}: the LEM's long elements run along the coordinate axes, so the pressing direction must be ±x, ±y or ±z; "
            f"got {np.round(d, 6).tolist()} (rotate the specimen and the recorded poses, or use --model fem)"
        )
    return k, (1 if d[k] > 0 else -1)


def _site_secant(rec: Recording) -> np.ndarray:
    """Per-site secant stiffness F/δ [N/m] at the deepest recorded point (max over trials)."""
    out = []
    for s in rec.sites:
        ks = []
        for t in s.trials:
            i = int(np.argmax(t.displacement))
            if t.displacement[i] > 0:
                ks.append(max(float(t.normal_force(s.direction)[i]), 1e-9) / float(t.displacement[i]))
        out.append(max(ks) if ks else 100.0)
    return np.asarray(out)


class LEMModel(Model):
    r"""LEM elasticities and surface tension fitted to an indentation or platen recording (module
    docstring for the bodies, tools, parameters and the rate-effect layer).

    Options: ``E_mode`` ("homogeneous" | "sites" | "regions"); ``spacing`` s [m] of the element
    grid (default: thigh 4 mm, rounded so that the echographic
    probe face is a whole number of columns wide; other specimens 1/16 of the largest extent, at most a third of the
    probe's contact size); ``families`` (other specimens: the axes, e.g. "xyz"; the pressing axis
    is anchored, the others two-ended); ``sector`` (thigh: ``half_angle_deg`` (40), ``half_length``
    [m] (0.045)); ``prony`` (QLV terms); ``n_depths`` (depth grid points per site, 12);
    ``fit_tension`` (True); ``tension`` [N/m] (start / fixed value, default β E₀ s with β = 0.5);
    ``E_init`` [Pa] (default: the recorded secant force at the deepest point over one
    reference LEM solve per site, the LEM being homogeneous of degree 1 in (E, k_T)); ``min_alignment`` (elements
    whose end facet has n·u below it cannot touch the tool, 0.5); ``max_elements`` (4000: the
    blocks are factored densely).  ``max_contacts`` is set to the number of elements the probe
    can reach at the deepest grid point (an exact bound, so the candidate set never truncates)."""

    name = "lem"

    def __init__(
        self,
        rec: Recording,
        *,
        E_mode: str = "homogeneous",
        spacing: float | None = None,
        families: str | Sequence | None = None,
        sector: Mapping | None = None,
        prony: int | None = None,
        n_depths: int = 12,
        fit_tension: bool = True,
        tension: float | None = None,
        E_init: float | None = None,
        min_alignment: float = 0.5,
        max_elements: int = 4000,
    ):
        from .. import lem

        if E_mode not in E_MODES:
            raise ModelError(f"E_mode must be one of {list(E_MODES)}, got {E_mode!r}")
        if not (isinstance(n_depths, int) and n_depths >= 2):
            raise ModelError(f"n_depths must be an integer ≥ 2 (depth grid points per site), got {n_depths!r}")
        if spacing is not None and not (np.isfinite(spacing) and spacing > 0):
            raise ModelError(f"spacing must be a positive length [m], got {spacing!r}")
        if tension is not None and not (np.isfinite(tension) and tension > 0):
            raise ModelError(f"tension must be a positive spring constant [N/m], got {tension!r}")
        if E_init is not None and not (np.isfinite(E_init) and E_init > 0):
            raise ModelError(f"E_init must be a positive modulus [Pa], got {E_init!r}")
        if not (0.0 <= min_alignment < 1.0):
            raise ModelError(f"min_alignment must lie in [0, 1), got {min_alignment!r}")
        if rec.protocol not in ("indentation", "platen_compression"):
            raise ModelError(f"the LEM model fits 'indentation' or 'platen_compression' recordings, got {rec.protocol!r}")
        self.rec, self.E_mode = rec, E_mode
        speeds = {t.label for s in rec.sites for t in s.trials}
        if prony is None:
            prony = 2 if len(speeds) > 1 else 0
        if not (isinstance(prony, int) and prony >= 0):
            raise ModelError(f"prony must be an integer ≥ 0 (number of QLV Prony terms), got {prony!r}")
        self.n_prony = int(prony)
        self.viscosity = "qlv" if self.n_prony > 0 else "none"
        self.grid = depth_grids(rec, n_depths)
        dmax = float(self.grid.max())
        S_ = len(rec.sites)
        pr = rec.probe
        if rec.protocol == "platen_compression":
            self.mode = "platen"
            if pr.kind != "platen":
                raise ModelError(f"platen compression needs a platen probe, got {pr.kind!r}")
        elif rec.specimen.generator == "thigh":
            self.mode = "sector"
        else:
            self.mode = "mesh"
        if pr.kind == "platen" and self.mode != "platen":
            raise ModelError("a platen probe is modelled only with protocol 'platen_compression'")
        if E_mode == "sites" and self.mode != "sector":
            raise ModelError("E_mode='sites' interpolates E in angle around a thigh (specimen generator 'thigh'); use 'homogeneous' or 'regions'")
        if self.mode == "sector" and families is not None and _families_str(families) != "x":
            raise ModelError(
                "the thigh sector uses one family of elements along the pressing axis (anchored on the femur and the cut faces); "
                "do not set families (other families would end on the clamped cut faces)"
            )
        # ---- the body -------------------------------------------------------------------------
        self.site_angles = np.zeros(S_)
        poses = []
        if self.mode == "sector":
            a = thigh_args(rec, self.name)
            sec = {"half_angle_deg": 40.0, "half_length": 0.045}
            unknown = set(dict(sector or {})) - set(sec)
            if unknown:
                raise ModelError(f"unknown sector option(s) {sorted(unknown)}; use {sorted(sec)}")
            sec.update(dict(sector or {}))
            Th0 = math.radians(float(sec["half_angle_deg"]))
            if not (0 < Th0 < math.radians(80.0)):
                raise ModelError(f"sector half_angle_deg must lie in (0, 80), got {sec['half_angle_deg']}")
            R, Rb = a["outer_radius"], a["bone_radius"]
            Z0 = float(sec["half_length"])
            if not Z0 > 0:
                raise ModelError(f"sector half_length must be > 0 [m], got {Z0}")
            s0 = float(spacing or 0.004)
            if pr.kind == "echographic":
                n_w = max(2, int(round(pr.width / s0)))
                s0 = pr.width / n_w  # a whole number of columns across the probe face
            fams, support = ("x",), "-x"

            def make_mesh(s):
                """Sector surface whose ray grid puts the probe face edges midway between rays."""
                ny = int(math.ceil(2 * R * math.sin(Th0) / s - 1e-9))
                nz = int(math.ceil(2 * Z0 / s - 1e-9))
                if pr.kind == "echographic":
                    if ny % 2 != round(pr.width / s) % 2:
                        ny += 1

                    # along the probe: the parity whose ray centres lie farthest from the face ends ±L/2
                    def gap(n):
                        c = (np.arange(n) - 0.5 * (n - 1)) * s
                        return float(np.min(np.abs(np.abs(c) - 0.5 * pr.length)))

                    if gap(nz + 1) > gap(nz):
                        nz += 1
                Th = math.asin(min((ny - 0.5) * s / (2 * R), 0.99))
                Z = 0.5 * (nz - 0.5) * s
                n_th = max(8, int(math.ceil(2 * Th * R / s)))
                m = G.thigh_sector(bone_radius=Rb, outer_radius=R, skin_thickness=0.0, half_angle=Th, half_length=Z, n_r=1, n_theta=n_th, n_z=4, n_skin=0, grading=0.0)
                return m, dict(sec, half_angle_deg=math.degrees(Th), half_length=Z, n_theta=n_th, rays=[ny, nz])

            for k, site in enumerate(rec.sites):
                self.site_angles[k] = G.site_angle(site.contact_point)
                Rm = G.rotation_z(-self.site_angles[k])
                cp = Rm @ np.asarray(site.contact_point, float)
                cp[2] = 0.0
                d, ax = Rm @ np.asarray(site.direction, float), Rm @ np.asarray(site.axis, float)
                if abs(d[0] + 1.0) > 0.05:
                    raise ModelError(
                        f"sites/{site.name}: the LEM thigh model presses the probe normal to the skin (toward the thigh axis); the recorded direction is {np.round(site.direction, 4).tolist()}"
                    )
                poses.append((cp, np.array([-1.0, 0.0, 0.0]), ax))
        else:
            mesh0 = rec.specimen.build(rec.base_dir)
            axes = {_axis_of(s.direction, f"sites/{s.name}") for s in rec.sites}
            if len(axes) != 1:
                raise ModelError(f"every site must press along the same axis and sense for one LEM body (anchored opposite the probe); got {sorted(axes)}")
            ((k_ax, sgn),) = axes
            support = ("-" if sgn < 0 else "+") + "xyz"[k_ax]
            if self.mode == "platen":
                if k_ax != 2:
                    raise ModelError("platen compression is modelled with the platens normal to z; give direction [0, 0, -1] or [0, 0, 1]")
                fams = tuple(_families_str(families or "xyz"))
                if len(fams) < 2:
                    raise ModelError("an incompressible LEM body between platens needs at least two element families (the sides must bulge); use families='xyz'")
            else:
                fams = tuple(_families_str(families or "xyz"[k_ax]))
            if "xyz"[k_ax] not in fams:
                raise ModelError(f"families {''.join(fams)!r} must include the pressing axis {'xyz'[k_ax]!r}")
            ext = float(np.max(mesh0.nodes.max(0) - mesh0.nodes.min(0)))
            if spacing is None:
                size = {"sphere": lambda: math.sqrt(2 * (pr.radius or 0.01) * dmax), "flat_punch": lambda: pr.radius, "echographic": lambda: pr.width, "platen": lambda: ext}[pr.kind]()
                spacing = min(ext / 16.0, size / 3.0)
            s0 = float(spacing)
            for site in rec.sites:
                poses.append(tuple(np.asarray(v, float) for v in (site.contact_point, site.direction, site.axis)))

            def make_mesh(s):
                return mesh0, None

        self.min_alignment = float(min_alignment)
        self.poses = tuple(tuple(jnp.asarray(v) for v in q) for q in poses)
        # a tool thick enough that no free end passes through it
        self.thickness = float(max(4.0 * dmax, pr.width or 0.0, pr.radius or 0.0, 4.0 * s0))
        # ---- the body; the spacing is shrunk (×0.97) while a ray grazes the deepest tool's edge ------
        s = s0
        for _ in range(8):
            mesh, self._sector = make_mesh(s)
            try:
                body = lem.build(mesh, s, families=fams, mode="anchored", support=support, E=1.0, tension=0.0)
            except lem.LEMError as err:
                raise ModelError(f"the LEM body cannot be built from the specimen: {err}") from None
            if body.n > max_elements:
                raise ModelError(
                    f"the LEM body has {body.n} long elements (> max_elements = {max_elements}; its blocks are factored densely); use a coarser spacing (now {s:.4g} m) or raise max_elements"
                )
            hits, graze = self._reachable(lem, body, pr, s)
            if not graze:
                break
            s *= 0.97
        else:
            raise ModelError(f"rays of the LEM grid keep grazing the probe's edge (spacing {s0:.4g} m); give another spacing")
        self.specimen_mesh, self.body, self.spacing = mesh, body, float(s)
        self.families, self.support = "".join(fams), support
        # exact candidate bound: every element the deepest tool can reach
        if max(hits) == 0:
            raise ModelError(
                "the probe reaches no long element at the deepest recorded displacement; check the contact points and directions "
                "(the probe must touch the specimen surface at zero displacement) or use a finer spacing"
            )
        self.max_contacts = int(max(hits))
        # ---- element fields ------------------------------------------------------------------
        mid = np.asarray(body.midpoint)
        el_angle = np.arctan2(mid[:, 1], mid[:, 0])
        if self.mode == "sector":
            self.W_el = jnp.asarray(np.stack([G.angle_weights(el_angle + self.site_angles[s], self.site_angles) for s in range(S_)]))  # (S, n, S)
        self.region_of = None
        if E_mode == "regions":
            regs = _point_regions(mesh, mid)
            present = sorted(set(np.unique(regs).tolist()))
            if len(present) < 2:
                raise ModelError(f"E_mode='regions': the LEM elements lie in one region ({mesh.region_names[present[0]]!r}) of the specimen; use E_mode='homogeneous'")
            self.regions = [mesh.region_names[k] for k in present]
            self.region_of = jnp.asarray(regs)
            self.region_ids = {mesh.region_names[k]: k for k in present}
        # ---- start values (the LEM is homogeneous of degree 1 in (E, k_T): scale a reference) -----
        if E_init is None:
            ref = self._reference_forces(lem)  # (S,) force at the deepest grid point for E = 1 Pa, k_T = β s
            obs = _site_secant(rec) * self.grid[:, -1]
            scale = obs / np.maximum(ref, 1e-300)
            E_site = np.clip(scale, 10.0, 1e8)
            E0 = float(np.clip(np.median(scale), 10.0, 1e8))
        else:  # no reference solve (and no compilation) when the start is given
            E0 = float(E_init)
            E_site = np.full(S_, E0)
        tension0 = float(tension) if tension is not None else BETA * E0 * self.spacing
        self.fit_tension = bool(fit_tension) and body.n_pairs > 0
        self.tension_fixed = None if self.fit_tension else tension0
        tissue = "E_tissue" if self.mode == "sector" else "E"
        ps: list[Param] = []
        if E_mode == "homogeneous":
            ps.append(Param(tissue, "Pa", E0, doc="LEM elasticity of every long element", scale=True))
        elif E_mode == "sites":
            for k, site in enumerate(rec.sites):
                e = float(E_site[k])
                ps.append(Param(f"E_tissue[{site.name}]", "Pa", e, group="E_tissue", doc=f"LEM elasticity at {site.name} (interpolated in angle)", scale=True))
        else:
            for r in self.regions:
                ps.append(Param(f"E_{r}", "Pa", E0, doc=f"LEM elasticity of the elements in region {r}", scale=True))
        if self.fit_tension:
            ps.append(Param("tension", "N/m", tension0, doc="surface-tension spring constant k_T between neighbouring elements (uniform)", scale=True))
        ps += prony_params(self.n_prony, max_time_span(rec))
        self.params = tuple(ps)
        self.n_solves_per_call = S_ * (n_depths - 1)
        probe_as = {
            "sphere": "sphere",
            "flat_punch": "flat punch",
            "platen": "plane",
            "echographic": f"box punch {pr.width * 1e3:.3g} x {pr.length * 1e3:.3g} mm (the rounded rectangle as a rectangle)" if pr.kind == "echographic" else "",
        }[pr.kind]
        self._settings = dict(
            E_mode=E_mode,
            mode=self.mode,
            spacing=self.spacing,
            families=self.families,
            support=support,
            elements=int(body.n),
            tension_springs=int(body.n_pairs),
            blocks=int(body.n_groups),
            largest_block=int(body.nmax),
            max_contacts=self.max_contacts,
            probe_tool=probe_as,
            tool_thickness=self.thickness,
            fit_tension=self.fit_tension,
            tension_fixed=self.tension_fixed,
            prony=self.n_prony,
            n_depths=n_depths,
            min_alignment=self.min_alignment,
            volume_m3=float(body.volume),
            sector=self._sector,
            rate_effects=(
                "static elastic LEM; rate effects only through the QLV Prony layer on F_e(δ)"
                if self.n_prony
                else "none: the static elastic LEM curve F_e(δ) is compared with every sample (fit a loading branch or a quasi-static curve)"
            ),
            gravity="none (the recorded shape is the rest shape)",
            incompressible="ΔV = 0 (Pascal pressure, volume conservation)",
        )

    # --------------------------------------------------------------------------------------
    def settings(self) -> dict:
        return {**super().settings(), **self._settings}

    def _reachable(self, lem, body, probe, s) -> tuple[list[int], bool]:
        """Per site: the number of elements whose ray meets the deepest tool (the exact bound on
        contacts; 0 when the deepest tool does not reach the rest surface), and whether a lateral shift of the tool by 1e-6 s changes that set (a ray on
        the tool's edge: the contact set would depend on round-off)."""
        align = np.asarray(body.alignment) >= self.min_alignment
        counts, graze = [], False
        for k, (cp, d, ax) in enumerate(self.poses):
            dep = jnp.asarray(float(self.grid[k, -1]))
            e1 = np.cross(np.asarray(d), np.asarray(ax))
            sets = []
            for shift in (np.zeros(3), 1e-6 * s * np.asarray(ax), -1e-6 * s * np.asarray(ax), 1e-6 * s * e1, -1e-6 * s * e1):
                tl = lem_tool(probe, cp + jnp.asarray(shift), d, ax, dep, self.thickness)
                lo, _, hit = ray_interval_jit(tl, body.end, body.direction, body.length)
                sets.append(np.asarray(hit) & align)
                if not len(sets) > 1:
                    inside = sets[0] & (np.asarray(lo) <= 0.0)  # rest ends inside the deepest tool
            # a line meeting the tool is a possible contact (ends may also bulge out into it)
            counts.append(int(sets[0].sum()) if inside.any() else 0)
            graze |= any(np.any(x != sets[0]) for x in sets[1:])
        return counts, graze

    def _tool(self, cp, d, a, depth):
        return lem_tool(self.rec.probe, cp, d, a, depth, self.thickness)

    def _lem_params(self, E, kT):
        """The lem.make_params dict for element moduli E (n,) [Pa] and a uniform k_T [N/m]."""
        return {"E": E, "tension": jnp.broadcast_to(jnp.asarray(kT, E.dtype), (self.body.n_pairs,)), "density": jnp.zeros((), E.dtype)}

    def _site_force(self, prm, factor, cp, d, a, depths):
        """Normal force (n_d,) [N] of one site at the grid depths (0 at depth 0); ``factor`` of
        K_s for ``prm`` (computed on stop-gradient parameters: the solve's custom_jvp supplies
        the derivatives)."""
        from .. import lem

        body = self.body

        def at(dep):
            sol = lem.solve(body, prm, self._tool(cp, d, a, dep), factor=factor, gravity=None, max_contacts=self.max_contacts, min_alignment=self.min_alignment)
            return -jnp.dot(sol.tool_force, d)

        F = jax.vmap(at)(depths[1:])
        return jnp.concatenate([jnp.zeros((1,), F.dtype), F])

    def _reference_forces(self, lem) -> np.ndarray:
        """Force at each site's deepest grid point for E = 1 Pa and k_T = β · 1 Pa · s (host)."""
        prm = self._lem_params(jnp.ones(self.body.n), BETA * self.spacing)
        factor = lem.factorize(self.body, prm)
        out = []
        for k, (cp, d, ax) in enumerate(self.poses):
            sol = lem.solve(self.body, prm, self._tool(cp, d, ax, jnp.asarray(float(self.grid[k, -1]))), factor=factor, gravity=None, max_contacts=self.max_contacts, min_alignment=self.min_alignment)
            out.append(float(-jnp.dot(sol.tool_force, d)))
        return np.asarray(out)

    def element_E(self, p, s: int = 0):
        """LEM elasticity per element (n,) [Pa] for site ``s``."""
        n = self.body.n
        if self.E_mode == "homogeneous":
            return jnp.full((n,), 1.0) * p["E_tissue" if self.mode == "sector" else "E"]
        if self.E_mode == "sites":
            return self.W_el[s] @ jnp.stack([p[f"E_tissue[{q.name}]"] for q in self.rec.sites])
        E = jnp.zeros((n,))
        for r in self.regions:
            E = jnp.where(self.region_of == self.region_ids[r], p[f"E_{r}"], E)
        return E

    def site_dependence(self) -> np.ndarray | None:
        """E_mode "sites": site s depends on the site elasticities whose angular interpolation
        reaches one of its elements, and on every other parameter (tension, Prony terms)."""
        if self.E_mode != "sites":
            return None
        return site_moduli_dependence(self.W_el, self.params, self.rec)

    def tension_value(self, p):
        return p["tension"] if self.fit_tension else jnp.asarray(self.tension_fixed)

    def curves(self, p):
        """(F_e (S, n_d) [N], None): the static LEM force–depth curve of every site (pure JAX;
        exact jvp / grad through the LEM solves, module docstring)."""
        from .. import lem

        S_ = len(self.rec.sites)
        grid = jnp.asarray(self.grid)
        cp = jnp.stack([q[0] for q in self.poses])
        dd = jnp.stack([q[1] for q in self.poses])
        ax = jnp.stack([q[2] for q in self.poses])
        kT = self.tension_value(p)
        factorize = lambda prm: lem.factorize(self.body, jax.lax.stop_gradient(prm))  # noqa: E731
        if self.E_mode == "sites":  # each site its own material field: one factor per site
            Es = jnp.stack([self.element_E(p, s) for s in range(S_)])

            def one_site(E, c, d, a, depths):
                prm = self._lem_params(E, kT)
                return self._site_force(prm, factorize(prm), c, d, a, depths)

            return jax.vmap(one_site)(Es, cp, dd, ax, grid), None
        prm = self._lem_params(self.element_E(p), kT)  # the same body and material at every site: one factor
        factor = factorize(prm)
        return jax.vmap(lambda c, d, a, depths: self._site_force(prm, factor, c, d, a, depths))(cp, dd, ax, grid), None

    def diagnostics(self, p) -> dict:
        """Per site and grid depth (host NumPy): contacts, active-set convergence and the
        deepest end left inside the tool outside the contact set (0 when the candidate bound
        held) — for tests and reports."""
        from .. import lem

        out = {"n_contacts": [], "converged": [], "max_penetration": [], "pressure": []}
        kT = self.tension_value(p)
        for s, (cp, d, ax) in enumerate(self.poses):
            prm = self._lem_params(self.element_E(p, s), kT)
            factor = lem.factorize(self.body, prm)
            rows = {k: [] for k in out}
            for dep in self.grid[s, 1:]:
                sol = lem.solve(self.body, prm, self._tool(cp, d, ax, jnp.asarray(float(dep))), factor=factor, gravity=None, max_contacts=self.max_contacts, min_alignment=self.min_alignment)
                rows["n_contacts"].append(int(sol.n_contacts))
                rows["converged"].append(bool(sol.converged))
                rows["max_penetration"].append(float(sol.max_penetration))
                rows["pressure"].append(float(sol.pressure))
            for k in out:
                out[k].append(rows[k])
        return {k: np.asarray(v) for k, v in out.items()}


def _families_str(families) -> str:
    """Families as a sorted axis string ("x", "xz", …) from "xyz"-style text or a sequence."""
    if isinstance(families, str):
        items = list(families.replace(",", "").strip())
    else:
        items = list(families)
    names = []
    for f in items:
        f = {0: "x", 1: "y", 2: "z"}.get(f, f) if not isinstance(f, bool) else f
        if f not in ("x", "y", "z"):
            raise ModelError(f"families must name axes x, y, z (e.g. 'xyz' or ['x', 'z']), got {families!r}")
        names.append(f)
    if not names or len(set(names)) != len(names):
        raise ModelError(f"families must be 1 to 3 distinct axes, got {families!r}")
    return "".join(sorted(names))
