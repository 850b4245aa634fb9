"""Command line: ``tissuejax demo`` (more commands arrive with the solvers issue)."""

from __future__ import annotations

import argparse
import json
import sys
import time


def _demo(args: argparse.Namespace) -> int:
    """Build the benchmark beam, evaluate every energy model and print a summary."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tissuejax as tj
    from tissuejax.models import external, fem, springs

    mesh = tj.mesh.beam(args.res)
    print(mesh.summary())
    E, nu, rho = 50e3, 0.45, 1000.0
    params = fem.make_params(mesh, E, nu, rho)
    # a test deformation: 5 % stretch along x plus a bend z -> z - a x^2
    a = 2.0
    X = mesh.nodes
    x = jnp.asarray(X + np.stack([0.05 * X[:, 0], np.zeros(len(X)), -a * X[:, 0] ** 2], axis=1))
    mass = fem.lumped_mass(fem.make_body(mesh, "linear"), params.rho)
    eg = float(external.gravity_energy(x, mass) - external.gravity_energy(jnp.asarray(X), mass))
    rows = []
    for law in fem.LAWS:
        body = fem.make_body(mesh, law)
        e_fn = jax.jit(fem.energy)
        g_fn = jax.jit(jax.grad(fem.energy))
        t0 = time.perf_counter()
        e = float(e_fn(x, body, params))
        g = g_fn(x, body, params).block_until_ready()
        t1 = time.perf_counter()
        rows.append({"model": f"fem/{law}", "energy_J": e, "max_force_N": float(jnp.max(jnp.linalg.norm(g, axis=1))), "first_call_s": round(t1 - t0, 3)})
    sb = springs.edge_body(mesh, law="relative")
    # seed eq. (2) rigidity from E: k_ij ≈ E (l0)^2  (SPEC §2.2 engineering default)
    sp = springs.make_params(sb, k=E * np.asarray(sb.rest) ** 2, c=0.0)
    rows.append({"model": "springs/relative", "energy_J": float(springs.energy(x, sb, sp)), "max_force_N": float(jnp.max(jnp.linalg.norm(jax.grad(springs.energy)(x, sb, sp), axis=1))), "first_call_s": None})
    print(f"total mass {float(mass.sum()):.6g} kg; gravity work of the bend {eg:.6g} J (x64={tj.X64})")
    print(f"{'model':26s} {'energy [J]':>14s} {'max |f| [N]':>14s}")
    for r in rows:
        print(f"{r['model']:26s} {r['energy_J']:14.6e} {r['max_force_N']:14.6e}")
    if args.json:
        print(json.dumps(rows))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tissuejax", description="Differentiable soft-tissue simulation in JAX")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="build a mesh, evaluate the energy models and print a summary")
    p.add_argument("--res", default="base", help="beam resolution: base, r2 or r4 (default base)")
    p.add_argument("--json", action="store_true", help="also print the rows as JSON")
    p.set_defaults(func=_demo)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:  # user errors: one clear line
        print(f"tissuejax: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
