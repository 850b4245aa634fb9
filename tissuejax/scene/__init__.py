r"""Declarative scenes: a TOML file → a validated, typed :class:`Scene` (:func:`load_scene`) →
only the parts it names (:func:`build` → :class:`Built`) → a run that writes its outputs
(:func:`run_scene`).

The parsed description (frozen dataclasses, no arrays) is kept apart from the built objects
(meshes, the :class:`~tissuejax.solvers.system.System`, the parameter PyTree, the compiled
solve/step functions).  The builder composes only what the scene names: no contact term
without a ``[[tool]]``, no velocity state for a static scene, no stability bound for an
implicit scene, no gravity term without ``[gravity]``.

Every key is checked: an unknown or misspelled key at any level is an error that lists the
valid keys (and suggests the closest one); wrong types and out-of-range values are errors
naming the key path, e.g. ``body[0].material.nu must be in (-1, 0.5), got 0.7``.

Scene file reference (SI units throughout: m, s, kg, N, Pa)
------------------------------------------------------------

``[scene]``
    ``name`` (str, default: the file stem), ``description`` (str), ``kind`` =
    ``"static"`` (default; one equilibrium reached in ``solver.load_steps`` increments; the
    "time" of a static scene is the load factor s ∈ [0, 1], one frame per increment) |
    ``"quasistatic"`` (a sequence of static equilibria at times t_k, e.g. an indentation
    following a tool trajectory) | ``"dynamic"`` (time integration from rest).

``[[body]]`` (one or more; their nodes are concatenated in order into one system)
    ``name`` (default ``"body<i>"``; the energy-term name in ``params``), ``mesh`` (table,
    required, below), ``model`` = ``"fem"`` (default) | ``"springs"`` (a spring on every mesh
    edge), ``law`` (fem: one of :data:`tissuejax.models.fem.LAWS`, default
    ``"stable_neohookean"``; springs: one of ``springs.SPRING_LAWS``, default
    ``"relative"``), ``material`` = {``E`` [Pa] > 0, ``nu`` ∈ (−1, 0.5), ``rho`` [kg/m³] > 0}
    with optional per-region overrides ``[body.material.regions.<region>]`` {E, nu, rho}
    (FEM needs all three for every region; springs need ``rho`` for the lumped mass),
    ``springs`` = {``k`` (relative law [N], others [N/m]; default for ``"relative"``:
    E·l0²), ``c`` [N·s] ≥ 0 (stored in params; dashpots are not yet used by the solvers),
    ``dmax`` [m] (hyperbolic), ``beta`` [1/m] (exponential), ``k3`` [N/m³] (polynomial)},
    ``dtype`` = ``"float64"`` (default) | ``"float32"`` (all bodies must agree).

``body.mesh``
    ``{generator = NAME, ...its arguments}`` or ``{file = "path", region_names = [...]}``
    (path relative to the scene file; any volume format :func:`tissuejax.mesh.io.read_mesh`
    reads).  Generators: ``beam`` (``res`` = "base" | "r2" | "r4" | [nx, ny, nz], ``size``
    [3] m), ``box`` (``nx``, ``ny``, ``nz`` required, ``size``, ``origin``),
    ``layered_slab`` (``size_xy`` [2] m and ``layers`` = [{name, thickness [m], cells}, ...]
    bottom first, required; ``n_xy`` [2], ``origin``), ``thigh`` (``bone_radius``,
    ``outer_radius``, ``length``, ``skin_thickness`` [m], ``n_core``, ``n_tissue``,
    ``n_z``, ``include_bone``), ``cylinder`` (``radius``, ``height`` [m] required, ``n_xy``,
    ``n_z``, ``origin``), ``sphere_cap`` (the quarter model of a sphere touching at its apex,
    :func:`tissuejax.mesh.sphere_cap`: ``radius``, ``cap_radius`` (< radius), ``height`` (apex
    to the flat far face, > the cap's sag), ``fine_extent`` [m] required; ``n_fine`` = 10 equal
    cells over ``fine_extent`` then ``growth`` = 1.25 per cell, ``n_theta`` = 4, ``origin`` (the
    apex), ``facing`` = ``"up"`` | ``"down"``; node sets ``cap``, ``base``, ``outer``, ``x0``,
    ``y0``, ``axis``, ``apex``).  ``node_sets = {NAME = {min = [3], max = [3]}}`` adds named
    boxes.

Node selectors (``nodes = ...``)
    a node-set name of the mesh (e.g. ``"clamp"``, ``"tip"``, ``"bottom"``, ``"bone"``,
    ``"skin"``), ``"all"``, ``"surface"``, or a box ``{min = [x, y, z], max = [x, y, z]}``
    [m] (inclusive; ``inf``/``-inf`` allowed).  With several bodies add ``body = "name"``
    where a set name exists in more than one body (boxes and "all"/"surface" span all
    bodies unless ``body`` is given).

``[[constraint]]``
    ``type = "fixed"``: ``nodes``, ``body``, ``components`` (subset of ``"xyz"``, default
    all) held at rest.  ``type = "displacement"``: the same plus ``value`` = [ux, uy, uz] m
    (prescribed displacement of the selected components), ``ramp``, ``ramp_time``.  A later
    constraint overrides an earlier one on shared DOFs.

Ramps (``ramp = ...``, for displacements, gravity and loads)
    ``"load"`` (default): scaled by the load factor s of a static scene (s = 1 in the other
    kinds: applied in full from the start); ``"time"``: scaled by min(t / ramp_time, 1),
    ``ramp_time`` [s] > 0 defaulting to the scene's end time; ``"none"``: in full from the
    first solve.

``[gravity]``
    ``g`` [3] m/s² (default [0, 0, −9.81]), ``ramp``, ``ramp_time``.

``[[load]]``
    ``type = "force"``: ``name``, ``nodes``, ``body``, ``force`` [3] N (the total, spread
    over the nodes), ``distribution`` = ``"uniform"`` (equal shares, default) | ``"area"``
    (by lumped surface area), ``ramp``, ``ramp_time``.  ``type = "pressure"``: ``name``,
    ``nodes``, ``body``, ``pressure`` [Pa] (> 0 pushes inward) on the boundary triangles
    whose three nodes are selected (a dead load, :func:`tissuejax.terms.pressure_forces`),
    ``ramp``, ``ramp_time``.

``[[tool]]`` (rigid, frictionless penalty contact; its reaction force is recorded every frame)
    ``name``; ``shape`` = ``"sphere"`` (``radius``) | ``"plane"`` (``normal``) |
    ``"capsule"`` (``radius``, ``length``, ``axis`` of the segment) | ``"flat_punch"``
    (``radius``, ``height`` (default = radius), ``axis`` = pressing direction) |
    ``"box_punch"`` (``half_extents`` [3], ``axes`` [3][3] rows, default identity); a plane
    normal or punch axis defaults to the trajectory's direction.
    ``contact`` = {``stiffness`` (required; [Pa/m] with ``area_weighted = true``, the
    default, else [N/m]), ``eps`` [m] = 1e-4 (smooth onset), ``nodes`` = "surface",
    ``body``}.  ``trajectory`` moves the tool's reference point (sphere/punch/box centre,
    plane point, capsule mid-point): ``{type = "indent", start, direction, depth, t_load =
    1, t_hold = 0, t_unload = t_load}`` | ``{type = "linear", start, velocity [m/s], t_end
    [s]}`` | ``{type = "constant", position}`` | ``{type = "keyframes", times [s], positions
    [[3], ...]}``.

``[[tool]]`` with ``shape = "mesh"`` (a rigid tool given as a closed triangle surface:
:mod:`tissuejax.scene.mesh_tool`)
    ``name``; ``file`` (OBJ, STL, PLY, OFF; path relative to the scene file), ``scale`` = 1 (file
    units → m), ``origin`` [3] = [0, 0, 0] (the point of the file, in file units, that follows
    the trajectory: x = scale · (v − origin) + p(t)); ``trajectory`` as above (translation only;
    its position is the tool's reference point); ``contact`` = {``method`` = ``"barrier"``
    (default) | ``"penalty"``, ``dhat`` / ``stiffness`` / ``depth`` / ``capacity`` as in
    ``[[contact]]``, their defaults from the touched body's mean surface edge and Young's modulus,
    ``body`` (the body it touches; required when the scene has several)}.  The tool's vertices are
    kinematic nodes appended after the bodies' (zero mass, every DOF prescribed on the
    trajectory; in the outputs' positions, never in "all" / "surface" selections); its contact
    with the body is a contact energy term named after the tool.  The penalty acts on the body's
    surface nodes inside the tool (one-sided, like the analytic tools); the barrier keeps both
    surfaces intersection-free (the start must be; static and quasistatic runs carry the touched
    zone with the tool and bisect a step whose predicted motion would cross; dynamic scenes take
    the penalty only).  The surface must be closed and manifold (every edge in exactly two
    triangles, wound consistently): otherwise an error names the offending edges (vertex pairs,
    0-based); an inside-out surface (negative enclosed volume) is flipped with a warning.
    Recorded like the analytic tools (after them in the tool arrays): the force on the tool
    (−Σ contact forces on its vertices) [N], its reference point [m], the torque about it [N·m]
    (``/tools/torques``, every tool) and its contact zone on the body (facets with a vertex under
    contact force); ``<name>_depth`` / ``<name>_force`` outputs with a trajectory direction.

``[[contact]]`` (contact between bodies, or of a body with itself, as an energy term:
:mod:`tissuejax.collision.contact`)
    ``name`` (default ``"contact<i>"``; its term name), ``bodies`` = ["a", "b"] (two bodies)
    or ["a"] with ``self = true`` (self-contact), ``method`` = ``"barrier"`` (default: IPC log
    barrier on point–triangle and edge–edge distances below ``dhat`` [m], default a tenth of
    the bodies' mean surface edge; ``stiffness`` κ [Pa], default the smallest Young's modulus
    of the bodies; intersection-free: every Newton step is bounded by continuous collision
    detection, so the bodies must start apart and a self-contact's ``dhat`` must stay below
    the rest distance between surface features sharing no node — both are checked) |
    ``"penalty"`` (the seed's: ½ k A δ² on each node's interpenetration depth δ below the
    other surface; ``stiffness`` k [Pa/m], default 10 E_min / the mean surface edge;
    ``depth`` [m], the deepest interpenetration measured, default twice the mean surface
    edge; not for self-contact), ``capacity`` (candidate pairs per buffer; default from the
    surface sizes, grown with a warning when a run fills half of it), ``friction`` = 0 (only
    frictionless contact is implemented: a positive value is refused).  Each contact records
    per frame, in the results' outputs, ``<name>_force`` (the contact force on the last body
    named, (3,) [N]) and ``<name>_gap`` (the smallest distance between the surfaces within the
    activation distance [m], +∞ beyond it); the XDMF ``contact_force`` field includes it.
    ``body.velocity`` [m/s] (dynamic scenes) gives a body an initial velocity.

``[solver]``
    ``type`` = ``"static"`` (kinds static and quasistatic) | ``"implicit"`` (default for
    dynamic) | ``"explicit"`` | ``"ode"``.  Newton settings (static, implicit): ``method``
    ("newton" | "modified"), ``refresh``, ``linear`` ("cg" | "sor" | "direct"), ``precond``
    (one of ``linalg.linear.PRECONDITIONERS``: "block_jacobi", "jacobi", "none", "amg", "lu"), ``operator`` ("assembled" |
    "matrix_free"), ``rtol``, ``atol`` [N], ``max_iter``, ``lin_rtol``, ``lin_maxiter``,
    ``forcing``, ``omega``, ``omega_min``, ``line_search``, ``project`` (PSD-projected
    element Hessians, default true), ``sor_omega`` (see
    :class:`~tissuejax.solvers.newton.NewtonOptions`).  static: ``load_steps`` = 1, ``halvings``
    = 6 (a failed increment is retried as two halves, recursively).  quasistatic:
    ``n_steps`` = 20 or ``times`` [s], ``duration`` [s] (default the latest trajectory end,
    else 1), ``load_steps`` (for the first equilibrium), ``halvings`` = 4.  implicit:
    ``dt`` [s] = 1/60, ``duration`` [s] = 1, ``alpha`` [1/s], ``beta`` [s], ``baraff_witkin``,
    ``halvings`` = 4.  explicit: ``dt`` [s] or ``"auto"`` (``safety`` × the stable step,
    safety = 0.9), ``duration``, ``alpha``, ``beta``, ``scheme`` ("symplectic" |
    "forward"); a dt above the stability bound 2/ω_max is refused.  ode (diffrax): ``dt``
    [s] (the output interval; steps are adaptive), ``duration``, ``alpha``, ``beta``,
    ``method`` ("tsit5" | "dopri5" | "kvaerno5"), ``rtol``, ``atol``, ``max_steps``.

``[output]``
    ``every`` = 1 (a frame every n steps; the last step always), ``xdmf`` = true, ``hdf5``
    = true, ``plot`` = true, ``positions`` = true (positions in the HDF5 file), ``probes``
    = [{``name``, ``type``, ``nodes`` | ``point``, ``body``, ``component`` = "xyz" | "x" |
    "y" | "z" | "norm", ``term``}, ...]: ``mean_displacement`` (mean u over the nodes [m]),
    ``max_displacement`` (largest ‖u‖, or the signed component of largest magnitude [m]),
    ``point_displacement`` (u of the node nearest to ``point`` [m]), ``reaction`` (Σ ∂E/∂x
    over the nodes: the force the supports apply to the body [N]), ``energy`` (of ``term``,
    default the total [J]).

Outputs of :func:`run_scene` in its directory: ``frames.xdmf`` + ``frames.h5`` (ParaView;
displacement ``u`` and, with tools, ``contact_force`` per node), ``results.h5``
(:func:`tissuejax.output.write_results` schema: positions, tool forces, positions and torques,
per-frame solver statistics, probes, parameters, the scene text, the status), ``plot.png``
(tool force against indentation depth, else the first probe against time or load) and, when
a run diverges or is interrupted, ``state.h5`` (:func:`tissuejax.output.save_state`).
"""

from __future__ import annotations

# The package's modules: keys (value converters and messages), schema (the pydantic tables of
# every file: validator, Python builder, JSON Schema), spec (the description and its checks),
# kinds (the body-kind registry), build (Built), run (runners and outputs).  The names of spec,
# build and run are importable from tissuejax.scene; the tables as tissuejax.scene.schema.
from . import keys, schema  # noqa: F401
from .spec import (  # noqa: F401
    BODY_KEYS,
    BOX_KEYS,
    BodySpec,
    COMPONENTS,
    CONSTRAINT_KEYS,
    CONTACT_KEYS,
    ConstraintSpec,
    BodyContactSpec,
    ContactSpec,
    FILES,
    FILE_KEYS,
    GENERATOR_ARGS,
    GENERATORS,
    GRAVITY_KEYS,
    GravitySpec,
    KIND_SOLVERS,
    LAYER_KEYS,
    LOAD_KEYS,
    LoadSpec,
    MATERIAL_KEYS,
    MaterialSpec,
    MeshSpec,
    NEWTON_KEYS,
    ODE_METHODS,
    OUTPUT_KEYS,
    OutputSpec,
    PROBE_KEYS,
    ProbeSpec,
    RAMPS,
    RAMP_KEYS,
    REGION_KEYS,
    RUN_FILES,
    Ramp,
    SCENE_KEYS,
    SCENE_KINDS,
    SHAPE_KEYS,
    SOLVER_KEYS,
    SOLVER_TYPES,
    SPRING_KEYS,
    SPRING_LAW_PARAMS,
    Scene,
    SceneInfo,
    Selector,
    SolverSpec,
    SpringSpec,
    TOOL_KEYS,
    TOP_KEYS,
    TRAJECTORY_KEYS,
    ToolSpec,
    TrajectorySpec,
    apply_overrides,
    builtin,
    builtin_path,
    list_builtin,
    load_scene,
    parse_scene,
    from_model,
    trajectory_spec,
    output_spec,
)
from .build import (  # noqa: F401
    Built,
    BuiltBody,
    BuiltTool,
    Drive,
    Probe,
    FrameContext,
    box_nodes,
    make_tool,
    ramp_factor,
    scene_error,
    build,
    tool_travel_per_step,
)
from .run import (  # noqa: F401
    RUNNERS,
    Recorder,
    contact_predictor,
    io_failure,
    untouched_tools,
    publish_run,
    run_scene,
)
from .kinds import BODY_KIND_MODULES, BodyKind, body_kinds, register_body_kind  # noqa: F401
from ..errors import SceneError, SolverError  # noqa: F401

__all__ = [
    "SceneError",
    "Scene",
    "SceneInfo",
    "MeshSpec",
    "MaterialSpec",
    "SpringSpec",
    "BodySpec",
    "Selector",
    "Ramp",
    "ConstraintSpec",
    "GravitySpec",
    "LoadSpec",
    "ContactSpec",
    "BodyContactSpec",
    "TrajectorySpec",
    "ToolSpec",
    "SolverSpec",
    "ProbeSpec",
    "OutputSpec",
    "Built",
    "BuiltBody",
    "BuiltTool",
    "Probe",
    "Drive",
    "load_scene",
    "parse_scene",
    "apply_overrides",
    "build",
    "run_scene",
    "builtin",
    "builtin_path",
    "list_builtin",
    "SolverError",
    "BodyKind",
    "register_body_kind",
    "body_kinds",
]
