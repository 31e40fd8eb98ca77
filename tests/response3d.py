"""A 3-D design response (DESIGN.md §8-§9) built from physics computed here, for the viewer's and
the figures' tests while the 3-D design engine is not on the wire yet.

Every reached shape is a true equilibrium of the 3-D rigid-link chain
(``solvers.spatial.equilibrium``, continued step to step as the insertion pushes a straight
segment out at the base), its frames the quaternions of the link orientations
(``solvers.spatial.quaternions``), its stability the chain's own Hessian test. The
magnetisation is a fixed, twisted profile at the full magnitude C; the fields are chosen by
hand, not designed. With a coil set or two permanent magnets the commands are chosen so that
the source produces the step's field at the tip link's centre (coils: minimum-norm currents;
magnets: hand-made poses whose field is what the chain then sees at its tip, iterated to a
fixed point), and ``field_at_links_t`` is the source's true field at every link centre. The
shapes are equilibria in that tip field taken as uniform: a drawing fixture, not a design.

The clearances are surface to surface (tentacle = capsules of radius r), sampled along each
link (50 points): good to ~1e-6 m here, which is all a drawing needs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from solvers.model import Tentacle
from solvers.sources import Coils, LoopCoil, Magnet, PermanentMagnets, magnet_poses
from solvers.spatial import SpatialChain, SpatialEnvironment, equilibrium, quaternions

MU0 = 4e-7 * math.pi
RADIUS_M = 0.001


def _unit(v: Any) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _samples(points: np.ndarray, per_link: int = 50) -> np.ndarray:
    t = np.linspace(0.0, 1.0, per_link)[:, None, None]
    a, b = points[:-1][None], points[1:][None]
    return (a + t * (b - a)).reshape(-1, 3)


def _polyline_distance(q: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each q (P, 3) to a polyline (M, 3), and the segment parameter's index."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pmi,mi->pm", q[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(q[:, None] - nearest, axis=2)
    return d.min(axis=1), d.argmin(axis=1)


def _polyline_nearest(q: np.ndarray,
                      line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance of each q (P, 3) to a polyline, the nearest segment and its parameter t."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pmi,mi->pm", q[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0, 1)
    d = np.linalg.norm(q[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)
    best = d.argmin(axis=1)
    rows = np.arange(len(q))
    return d[rows, best], best, t[rows, best]


def _triangle_distance(q: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance of each q (P, 3) to a triangle mesh, by dense barycentric sampling (20x20)."""
    u, v = np.meshgrid(np.linspace(0, 1, 21), np.linspace(0, 1, 21))
    keep = u + v <= 1.0
    u, v = u[keep], v[keep]
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    surface = (a[:, None] + u[None, :, None] * (b - a)[:, None]
               + v[None, :, None] * (c - a)[:, None]).reshape(-1, 3)
    return np.linalg.norm(q[:, None] - surface[None], axis=2).min(axis=1)


def clearances(points: np.ndarray, obstacles: list[dict[str, Any]]) -> list[np.ndarray]:
    """Per obstacle, the clearance [m] of each link (N,) of a shape's points (N+1, 3)."""
    n_links = len(points) - 1
    q = _samples(points)
    out = []
    for o in obstacles:
        if "center_m" in o:
            d = np.linalg.norm(q - np.asarray(o["center_m"]), axis=1) - o["radius_m"] - RADIUS_M
        elif "polyline_m" in o:
            d = _polyline_distance(q, np.asarray(o["polyline_m"]))[0] - o["radius_m"] - RADIUS_M
        elif "lumen" in o:
            lumen = o["lumen"]
            line = np.asarray(lumen["centerline_m"])
            distance, segment, t = _polyline_nearest(q, line)
            r = np.broadcast_to(np.asarray(lumen["radius_m"], dtype=float), (len(line),))
            d = (1 - t) * r[segment] + t * r[segment + 1] - RADIUS_M - distance
        else:
            mesh = o["mesh"]
            d = _triangle_distance(q, np.asarray(mesh["vertices_m"]),
                                   np.asarray(mesh["triangles"])) - RADIUS_M
        out.append(d.reshape(-1, n_links).min(axis=0))
    return out


def _box_mesh(centre: Any, half: Any) -> dict[str, Any]:
    """A closed box, outward-oriented triangles (a stand-in for a segmented structure)."""
    c, h = np.asarray(centre, float), np.asarray(half, float)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    vertices = c + corners * h
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = []
    for a, b, cc, d in faces:
        triangles += [[a, b, cc], [a, cc, d]]
    return {"mesh": {"vertices_m": vertices.tolist(), "triangles": triangles}}


def _coil_set() -> tuple[list[dict[str, Any]], Coils]:
    """Three pairs of loops on the axes around the workspace (a Helmholtz-like cube)."""
    specs = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            centre = np.zeros(3)
            centre[axis] = sign * 0.09
            centre[1] -= 0.03  # the workspace's centre is below the introducer
            normal = np.zeros(3)
            normal[axis] = -sign  # pointing inwards
            specs.append({"center_m": centre.tolist(), "normal": normal.tolist(),
                          "radius_m": 0.06, "turns": 200, "resistance_ohm": 1.5})
    source = Coils([LoopCoil(center_m=tuple(s["center_m"]), normal=tuple(s["normal"]),
                             radius_m=s["radius_m"], turns=s["turns"],
                             resistance_ohm=s["resistance_ohm"]) for s in specs],
                   max_current_a=20.0)
    return specs, source


def _magnet_set() -> tuple[list[dict[str, Any]], PermanentMagnets]:
    specs = [
        {"shape": "cylinder", "dimensions_m": [0.04, 0.04], "remanence_t": 1.3,
         "workspace": {"min_m": [-0.2, -0.2, -0.2], "max_m": [0.2, 0.2, 0.2]},
         "min_distance_m": 0.02},
        {"shape": "cuboid", "dimensions_m": [0.03, 0.03, 0.03], "remanence_t": 1.3,
         "workspace": {"min_m": [-0.2, -0.2, -0.2], "max_m": [0.2, 0.2, 0.2]},
         "min_distance_m": 0.02},
    ]
    source = PermanentMagnets([Magnet(shape=s["shape"], dimensions_m=tuple(s["dimensions_m"]),
                                      remanence_t=s["remanence_t"]) for s in specs])
    return specs, source


def _quaternion_about(axis: Any, angle: float) -> list[float]:
    u = _unit(axis)
    return [math.cos(angle / 2), *(math.sin(angle / 2) * u)]


def _baseline(tentacle: Tentacle, env: SpatialEnvironment, C: float,
              fields: list[np.ndarray]) -> dict[str, Any]:
    """The tip-driven catheter (every segment magnetised along its distal axis, e_ins) in the
    same fields: its reached shapes, continued step to step as the design's."""
    mu = np.tile(C * env.e_ins, (tentacle.n_segments, 1))
    shapes, phi = [], np.zeros((0, 3))
    L = tentacle.links_per_segment
    for k, B in enumerate(fields, start=1):
        chain = SpatialChain.at_step(tentacle, env, k)
        eq = equilibrium(chain, np.vstack([np.zeros((L, 3)), phi]), mu, B)
        phi = eq.phi
        _, points = chain.kinematics(eq.R)
        shapes.append({"step": k, "joint_angles_rad": eq.phi[:, 2].tolist(),
                       "joint_rotations_rad": eq.phi.tolist(),
                       "frames": quaternions(eq.R).tolist(), "points_m": points.tolist(),
                       "stable": bool(eq.positive_definite and eq.converged),
                       "min_hessian_eigenvalue": chain.stability(eq.R, eq.hessian)[1],
                       "snap_through": False, "min_clearance_m": None, "contacts": []})
    return {"magnetization": [{"segment": s + 1, "vector_a_m2": mu[s].tolist(),
                               "angle_rad": 0.0} for s in range(tentacle.n_segments)],
            "fields": [{"step": k + 1, "vector_t": np.asarray(b).tolist()}
                       for k, b in enumerate(fields)],
            "shapes": shapes,
            "metrics": dict.fromkeys(("tip_rms_x_m", "shape_rms_x_m", "final_tip_x_m",
                                      "tip_rms_m", "shape_rms_m", "final_tip_m",
                                      "residual_norm_n_m")),
            "shape_error_reduction": None}


def response3d(source: str = "uniform", *, links_per_segment: int = 1,
               n_segments: int = 4) -> tuple[dict[str, Any], dict[str, Any]]:
    """(request, response) of a small 3-D insertion, shaped as DESIGN.md §8-§9.

    ``source``: "uniform", "coils" or "magnets" (then ``actuation.source`` and
    ``actuation_commands`` are filled in and every shape carries ``field_at_links_t``).
    """
    tentacle = Tentacle(n_segments=n_segments, links_per_segment=links_per_segment)
    env = SpatialEnvironment()
    e_ins = env.e_ins
    C = tentacle.remanence / MU0 * math.pi * tentacle.radius**2 * tentacle.magnetic_length
    # a twisted profile, row 0 = tip: out of the plane of the first two
    directions = [[0.0, 0.3, 1.0], [1.0, 0.2, 0.0], [0.0, -0.4, -1.0], [-1.0, 0.5, 0.3],
                  [0.6, 0.0, 0.8], [-0.5, 0.2, -0.8]]
    mu = np.array([C * _unit(directions[s % len(directions)]) for s in range(n_segments)])
    fields = np.array([[0.012 * math.cos(0.9 * k), 0.004, 0.012 * math.sin(0.9 * k)]
                       for k in range(1, n_segments + 1)])

    coil_specs = magnet_specs = None
    coils = magnets = None
    if source == "coils":
        coil_specs, coils = _coil_set()
    elif source == "magnets":
        magnet_specs, magnets = _magnet_set()
    elif source != "uniform":
        raise ValueError(f"unknown source {source!r}")

    shapes, commands, tip_fields = [], [], []
    phi_prev = np.zeros((0, 3))
    for k in range(1, n_segments + 1):
        chain = SpatialChain.at_step(tentacle, env, k)
        phi0 = np.vstack([np.zeros((links_per_segment, 3)), phi_prev])  # pushed out at the base
        B = fields[k - 1]
        command: Any = None
        if magnets is not None:
            # two magnets circling the workspace, axes towards the tentacle
            a = 0.6 * k
            positions = np.array([[0.12 * math.cos(a), -0.03, 0.12 * math.sin(a)],
                                  [-0.1, -0.06 - 0.01 * k, 0.08 * math.cos(a)]])
            orientations = np.array([_quaternion_about([0, 1, 0], -a - math.pi / 2),
                                     _quaternion_about([1, 0, 0], 0.4 * k)])
            command = magnet_poses(positions, orientations)
        for _ in range(6):  # the tip field and the shape agree at a fixed point
            eq = equilibrium(chain, phi0, mu, B)
            tip = chain.centres(eq.R)[-1:]
            if coils is not None:
                A = coils.per_ampere(tip, curvature=False)[0][0]  # (3, n_coils)
                command = np.linalg.lstsq(A, fields[k - 1], rcond=None)[0]
            B_new = (coils or magnets).at(command, tip, curvature=False).field_t[0] \
                if command is not None else B
            if np.linalg.norm(B_new - B) <= 1e-9:
                break
            B = B_new
        eq = equilibrium(chain, phi0, mu, B)
        phi_prev = eq.phi
        _, points = chain.kinematics(eq.R)
        _, lam = chain.stability(eq.R, eq.hessian)
        shape: dict[str, Any] = {
            "step": k,
            # on the wire, the component about the body z axis (the in-plane angle in z = 0)
            "joint_angles_rad": eq.phi[:, 2].tolist(),
            "joint_rotations_rad": eq.phi.tolist(),
            "frames": quaternions(eq.R).tolist(),
            "points_m": points.tolist(),
            "stable": bool(eq.positive_definite and eq.converged),
            "min_hessian_eigenvalue": lam,
            "snap_through": False,
            "min_clearance_m": None,
            "contacts": [],
            "residual_norm_n_m": eq.torque_norm,
        }
        if command is not None:
            centres = chain.centres(eq.R)
            shape["field_at_links_t"] = (coils or magnets).at(
                command, centres, curvature=False).field_t.tolist()
            commands.append(command)
        shapes.append(shape)
        tip_fields.append(B)

    final = np.asarray(shapes[-1]["points_m"])
    # the desired path: the final shape bent a little further out of the plane
    bend = np.linspace(0.0, 1.0, len(final))[:, None] ** 2 * np.array([0.0, 0.0, 0.0015])
    desired = final + bend
    path = desired[:: links_per_segment]
    mid = final[len(final) // 2]
    obstacles: list[dict[str, Any]] = [
        # a sphere that the tip touches at the last step (a contact to draw)
        {"center_m": (final[-1] + 0.0025 * _unit(final[-1] - final[-2])
                      + np.array([0.0, 0.0, 0.0])).tolist(), "radius_m": 0.0016},
        {"polyline_m": [[0.012, 0.0, -0.01], [0.012, -0.03, 0.0], [0.014, -0.06, 0.01]],
         "radius_m": 0.0015},
        # a lumen narrowing towards the tip: one radius per centreline point
        {"lumen": {"centerline_m": np.vstack([[0.0, 0.005, 0.0], desired]).tolist(),
                   "radius_m": np.linspace(0.0065, 0.0055, len(desired) + 1).tolist()}},
        _box_mesh(mid + np.array([-0.012, 0.0, 0.0]), [0.003, 0.006, 0.004]),
    ]
    rows = [clearances(np.asarray(s["points_m"]), obstacles) for s in shapes]
    for shape, per_obstacle in zip(shapes, rows, strict=True):
        shape["min_clearance_m"] = float(min(c.min() for c in per_obstacle))
        shape["contacts"] = [{"obstacle": i, "link": int(j + 1), "clearance_m": float(c[j])}
                             for i, c in enumerate(per_obstacle) for j in np.flatnonzero(c < 0)]

    # errors against the desired chain's prefixes (follow-the-leader: step k = k L links)
    tip_errors, centre_errors = [], []
    for shape in shapes:
        p = np.asarray(shape["points_m"])
        d = desired[: len(p)]
        tip_errors.append(np.linalg.norm(p[-1] - d[-1]))
        c, dc = 0.5 * (p[1:] + p[:-1]), 0.5 * (d[1:] + d[:-1])
        centre_errors += list(np.linalg.norm(c - dc, axis=1))
    metrics = {"tip_rms_x_m": None, "shape_rms_x_m": None, "final_tip_x_m": None,
               "tip_rms_m": float(np.sqrt(np.mean(np.square(tip_errors)))),
               "shape_rms_m": float(np.sqrt(np.mean(np.square(centre_errors)))),
               "final_tip_m": float(tip_errors[-1]), "residual_norm_n_m": None}
    max_field_t = 0.02
    stable = all(s["stable"] for s in shapes)
    least = min(s["min_clearance_m"] for s in shapes)
    within = all(float(np.linalg.norm(b)) <= max_field_t for b in tip_fields)
    assessment = {
        "admissible": stable and least >= 0 and within, "follows_path": False,
        "stable": stable, "snap_free": True, "contact_free": least >= 0,
        "within_field_limit": within, "min_clearance_m": least,
        "summary": "A 3-D test fixture: stable equilibria of a hand-made magnetisation; "
                   "the tip touches the sphere at the last step.",
    }
    actuation: dict[str, Any] = {"max_field_t": max_field_t}
    if coil_specs is not None:
        actuation["source"] = {"kind": "coils", "coils": coil_specs, "max_current_a": 20.0}
    elif magnet_specs is not None:
        actuation["source"] = {"kind": "permanent_magnets", "magnets": magnet_specs}
    request = {
        "path": {"points_m": path.tolist()},
        "obstacles": obstacles,
        "tentacle": {"n_segments": n_segments, "links_per_segment": links_per_segment,
                     "radius_m": tentacle.radius, "segment_length_m": tentacle.segment_length},
        "environment": {"gravity_m_per_s2": list(env.gravity),
                        "insertion_direction": list(env.insertion_direction)},
        "magnetization": {"mode": "fixed", "vectors_a_m2": mu.tolist()},
        "actuation": actuation,
    }
    response: dict[str, Any] = {
        "id": f"fixture3d-{source}-L{links_per_segment}",
        "created_at": "2026-01-01T00:00:00Z",
        "status": "converged",
        "message": "a 3-D fixture built in tests/response3d.py",
        "magnetization": [
            {"segment": s + 1, "vector_a_m2": mu[s].tolist(),
             "angle_rad": float(math.acos(np.clip(mu[s] @ e_ins / np.linalg.norm(mu[s]), -1, 1)))}
            for s in range(n_segments)],
        "fields": [{"step": k + 1, "vector_t": np.asarray(b).tolist()}
                   for k, b in enumerate(tip_fields)],
        "shapes": shapes,
        "desired": {"joint_angles_rad": [], "points_m": desired.tolist()},
        "metrics": metrics,
        "assessment": assessment,
        "baseline": _baseline(tentacle, env, C, tip_fields) if source == "uniform" else None,
        "warnings": [],
        "diagnostics": {"iterations": 0, "solve_time_s": 0.0, "starts": 1},
    }
    if commands:
        if coils is not None:
            response["actuation_commands"] = [
                {"step": k + 1, "currents_a": np.asarray(c).tolist()}
                for k, c in enumerate(commands)]
        else:
            response["actuation_commands"] = [
                {"step": k + 1, "magnets": [{"position_m": row[:3].tolist(),
                                             "orientation": row[3:].tolist()} for row in c]}
                for k, c in enumerate(commands)]
    return request, response



def response2d(source: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(request, response) of a planar insertion with a 3-D source (DESIGN.md §9: solved in
    the plane z = 0 with the in-plane field), the shapes from the planar engine
    (``solvers.forward.simulate``) in the field the source gives at the tip link's centre.

    Coils: the shapes are simulated in hand-made fields, then minimum-norm currents make the
    in-plane field at each step's tip centre equal to them. Magnets: hand-made poses; the
    fields are what they give at the simulated tip, iterated to a fixed point.
    """
    from solvers.forward import simulate
    from solvers.model import Environment

    tentacle = Tentacle()
    env = Environment()
    n = tentacle.n_segments
    C = tentacle.remanence / MU0 * math.pi * tentacle.radius**2 * tentacle.magnetic_length
    angles = [0.6, 2.0, -1.2, 2.6]  # from +x, body frame
    mu = C * np.array([[math.cos(a), math.sin(a)] for a in angles])
    fields = np.array([[0.01 * math.cos(0.5 + 0.7 * k), 0.01 * math.sin(0.5 + 0.7 * k)]
                       for k in range(1, n + 1)])
    if source == "coils":
        specs, src = _coil_set()
        shapes = simulate(tentacle, env, mu, fields)
        commands = []
        for k, shape in enumerate(shapes):
            tip = np.append(shape.centres[-1], 0.0)[None]
            A = src.per_ampere(tip, curvature=False)[0][0][:2]  # the in-plane rows
            commands.append(np.linalg.lstsq(A, fields[k], rcond=None)[0])
        source_spec: dict[str, Any] = {"kind": "coils", "coils": specs, "max_current_a": 20.0}
    elif source == "magnets":
        specs, src = _magnet_set()
        commands = [magnet_poses(
            [[0.1 * math.cos(0.5 * k), -0.02 - 0.01 * k, 0.06], [-0.09, -0.05, -0.05]],
            [_quaternion_about([0, 0, 1], 0.8 * k), _quaternion_about([0, 1, 0], 0.5)])
            for k in range(1, n + 1)]
        for _ in range(20):
            shapes = simulate(tentacle, env, mu, fields)
            tips = [np.append(s.centres[-1], 0.0)[None] for s in shapes]
            new = np.array([src.at(c, t, curvature=False).field_t[0][:2]
                            for c, t in zip(commands, tips, strict=True)])
            if np.abs(new - fields).max() <= 1e-10:
                break
            fields = new
        source_spec = {"kind": "permanent_magnets", "magnets": specs}
    else:
        raise ValueError(f"unknown source {source!r}")
    shapes = simulate(tentacle, env, mu, fields)
    out = []
    for shape, command in zip(shapes, commands, strict=True):
        centres = np.column_stack([shape.centres, np.zeros(len(shape.centres))])
        out.append({
            "step": shape.step, "joint_angles_rad": shape.joint_angles.tolist(),
            "points_m": shape.points.tolist(), "stable": bool(shape.stable),
            "min_hessian_eigenvalue": float(shape.min_hessian_eigenvalue),
            "snap_through": bool(shape.snap_through), "min_clearance_m": None, "contacts": [],
            "residual_norm_n_m": float(shape.residual_norm),
            "field_at_links_t": src.at(command, centres, curvature=False).field_t[:, :2].tolist(),
        })
    final = shapes[-1].points
    request = {
        "path": {"points_m": final.tolist()},
        "magnetization": {"mode": "fixed", "vectors_a_m2": mu.tolist()},
        "actuation": {"max_field_t": 0.02, "source": source_spec},
    }
    e_ins = env.insertion_direction
    response = {
        "id": f"fixture2d-{source}", "created_at": "2026-01-01T00:00:00Z",
        "status": "converged",
        "message": "a planar fixture with a source, built in tests/response3d.py",
        "magnetization": [{"segment": s + 1, "vector_a_m2": mu[s].tolist(),
                           "angle_rad": float(math.atan2(
                               e_ins[0] * mu[s][1] - e_ins[1] * mu[s][0],
                               e_ins[0] * mu[s][0] + e_ins[1] * mu[s][1]))}
                          for s in range(n)],
        "fields": [{"step": k + 1, "vector_t": fields[k].tolist()} for k in range(n)],
        "shapes": out,
        "desired": {"joint_angles_rad": shapes[-1].joint_angles.tolist(),
                    "points_m": final.tolist()},
        # not worked out for this fixture (its path is its own final shape): null, as the
        # wire says a quantity without a value is
        "metrics": dict.fromkeys(("tip_rms_x_m", "shape_rms_x_m", "final_tip_x_m", "tip_rms_m",
                                  "shape_rms_m", "final_tip_m", "residual_norm_n_m")),
        "assessment": {"admissible": all(s["stable"] for s in out), "follows_path": True,
                       "stable": all(s["stable"] for s in out), "snap_free": True,
                       "contact_free": True, "within_field_limit": True,
                       "min_clearance_m": None,
                       "summary": "A planar fixture whose path is its own final shape."},
        "baseline": None, "warnings": [],
        "diagnostics": {"iterations": 0, "solve_time_s": 0.0, "starts": 1},
        "actuation_commands": (
            [{"step": k + 1, "currents_a": c.tolist()} for k, c in enumerate(commands)]
            if source == "coils" else
            [{"step": k + 1, "magnets": [{"position_m": row[:3].tolist(),
                                          "orientation": row[3:].tolist()} for row in c]}
             for k, c in enumerate(commands)]),
    }
    return request, response
