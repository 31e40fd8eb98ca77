"""The forward insertion in a position-dependent source's field (forward.insert(source=)).

Truths: a source that is uniform but goes through the field-source path reproduces today's
uniform insertion; the reached shapes are equilibria of the chain energy assembled from
scratch with the field of an independent magpylib evaluation; the claimed field at the
links is magpylib's.
"""

from __future__ import annotations

from dataclasses import dataclass

import magpylib as magpy
import numpy as np
import pytest

from solvers.forward import insert
from solvers.model import Environment, Tentacle
from solvers.sources import Coils, FieldAtLinks, FieldJacobian, LoopCoil, Uniform
from solvers.spatial import SpatialEnvironment


@dataclass(frozen=True)
class ConstantField:
    """A uniform field that is not sources.Uniform: the insertion samples it link by link."""

    @property
    def tangent_size(self) -> int:
        return 3

    def at(self, command, points, *, curvature=True):
        N = len(points)
        return FieldAtLinks(
            field_t=np.tile(np.asarray(command, dtype=float), (N, 1)),
            gradient_t_per_m=np.zeros((N, 3, 3)),
            curvature_t_per_m2=np.zeros((N, 3, 3, 3)) if curvature else None,
        )

    def command_jacobian(self, command, points):
        N = len(points)
        return FieldJacobian(field=np.tile(np.eye(3), (N, 1, 1)), gradient=np.zeros((N, 3, 3, 3)))

    def retract(self, command, delta):
        return np.asarray(command, dtype=float) + delta

    def limits(self, command):
        return []


COILS = Coils(
    [
        LoopCoil(center_m=(0.07, -0.03, 0.0), normal=(-1, 0.1, 0), radius_m=0.04, turns=400),
        LoopCoil(center_m=(-0.02, -0.1, 0.0), normal=(0.2, 1, 0), radius_m=0.05, turns=400),
        LoopCoil(center_m=(0.0, -0.04, 0.08), normal=(0, 0, -1), radius_m=0.04, turns=400),
    ]
)
CURRENTS = np.array([[4.0, -3.0, 2.0], [-6.0, 5.0, 1.0], [7.0, 4.0, -3.0]])


def _moments(t: Tentacle, dim: int) -> np.ndarray:
    C = t.moment_magnitude
    mu = np.array([[0.0, -C], [C, 0.0], [0.0, C]])[: t.n_segments]
    return mu if dim == 2 else np.column_stack([mu, np.zeros(len(mu))])


@pytest.mark.parametrize("dim", [2, 3])
def test_a_uniform_field_through_the_source_path_gives_todays_insertion(dim):
    t = Tentacle(n_segments=3)
    env = Environment() if dim == 2 else SpatialEnvironment()
    mu = _moments(t, dim)
    B = np.array([[0.004, -0.006, 0.0], [-0.008, 0.003, 0.0], [0.006, 0.007, 0.0]])
    if dim == 3:
        B[:, 2] = [0.002, -0.003, 0.001]
    ref = insert(t, env, mu, B[:, :dim])
    got = insert(t, env, mu, B, source=ConstantField())
    for a, b in zip(ref.shapes, got.shapes, strict=True):
        np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-12)
        assert b.stable == a.stable and b.snap_through == a.snap_through and b.converged
        assert b.stability_margin == pytest.approx(a.stability_margin, rel=1e-8)
        np.testing.assert_allclose(b.field_at_links, np.tile(B[b.step - 1, :dim], (b.step, 1)))
    # sources.Uniform itself takes today's path, unchanged
    same = insert(t, env, mu, B[:, :dim], source=Uniform())
    for a, b in zip(ref.shapes, same.shapes, strict=True):
        np.testing.assert_array_equal(b.points, a.points)


def _magpylib_field(points3: np.ndarray, currents: np.ndarray) -> np.ndarray:
    """B (N, 3) [T] of COILS by magpylib's own Circle objects (turns as current x turns)."""
    total = np.zeros((len(points3), 3))
    for coil, current in zip(COILS.coils, currents, strict=True):
        loop = magpy.current.Circle(current=current * coil.turns, diameter=2 * coil.radius_m)
        n = np.asarray(coil.normal, dtype=float)
        n /= np.linalg.norm(n)
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(z, n)
        if np.linalg.norm(axis) > 1e-12:
            angle = np.degrees(np.arccos(np.clip(z @ n, -1, 1)))
            loop.rotate_from_angax(angle, axis / np.linalg.norm(axis), anchor=0)
        elif n[2] < 0:
            loop.rotate_from_angax(180.0, (1, 0, 0), anchor=0)
        loop.move(coil.center_m)
        total += loop.getB(points3)
    return total


def _energy(t, env, mu, currents, theta):
    """The planar chain energy from scratch, B from magpylib (links at one per segment)."""
    from solvers.chain import Chain

    chain = Chain(t, env, len(theta) * t.segment_length)
    e = chain.e_ins
    rot = [np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) for a in theta]
    d = np.array([r @ e for r in rot])
    p = np.vstack([np.zeros(2), np.cumsum(chain.h[:, None] * d, axis=0)])
    c = p[:-1] + 0.5 * chain.h[:, None] * d
    B = _magpylib_field(np.column_stack([c, np.zeros(len(c))]), currents)[:, :2]
    q = np.diff(theta, prepend=0.0)
    U = 0.5 * np.sum(chain.stiffness * q * q) - np.sum(chain.mass[:, None] * chain.g * c)
    for j in range(len(theta)):
        U -= (rot[j] @ (chain.fraction[j] * mu[chain.segment[j]])) @ B[j]
    return U


def test_planar_coil_insertion_reaches_equilibria_of_the_independent_field():
    t = Tentacle(n_segments=3)
    env = Environment()
    mu = _moments(t, 2)
    ins = insert(t, env, mu, CURRENTS, source=COILS)
    for shape in ins.shapes:
        assert shape.converged and shape.stable and not shape.snap_through
        k = shape.step
        centres3 = np.column_stack([shape.centres, np.zeros(k)])
        np.testing.assert_allclose(
            shape.field_at_links,
            _magpylib_field(centres3, CURRENTS[k - 1])[:, :2],
            rtol=0,
            atol=1e-12 * np.abs(shape.field_at_links).max(),
        )
        # the joint torques of the independently assembled energy vanish at the shape
        theta = np.cumsum(shape.joint_angles)
        h = 1e-6
        T = np.tril(np.ones((k, k)))  # theta = T q: rotating joint i turns links i..k
        dq = [
            (
                _energy(t, env, mu, CURRENTS[k - 1], theta + h * T[:, i])
                - _energy(t, env, mu, CURRENTS[k - 1], theta - h * T[:, i])
            )
            / (2 * h)
            for i in range(k)
        ]
        torque_scale = t.moment_magnitude * np.abs(shape.field_at_links).max()
        assert np.max(np.abs(dq)) < 1e-6 * torque_scale
    # the gradient matters: the same insertion in the field at each tip, uniform, differs
    tips = np.array([s.field_at_links[-1] for s in ins.shapes])
    uni = insert(t, env, mu, tips)
    assert (
        max(np.abs(a.points - b.points).max() for a, b in zip(ins.shapes, uni.shapes, strict=True))
        > 1e-5
    )


def test_spatial_coil_insertion_is_stable_and_claims_magpylibs_field():
    t = Tentacle(n_segments=2)
    mu = _moments(t, 3)
    mu[1, 2] = 0.3 * t.moment_magnitude
    ins = insert(t, SpatialEnvironment(), mu, CURRENTS[:2], source=COILS)
    for shape in ins.shapes:
        assert shape.converged and shape.stable and shape.frames is not None
        assert shape.residual_norm < 1e-12
        np.testing.assert_allclose(
            shape.field_at_links,
            _magpylib_field(shape.centres, CURRENTS[shape.step - 1]),
            rtol=0,
            atol=1e-12 * np.abs(shape.field_at_links).max(),
        )
    # out of the plane: the third coil pulls the tentacle off z = 0
    assert np.abs(ins.shapes[-1].points[:, 2]).max() > 1e-4


def test_commands_of_the_wrong_shape_are_a_problem_error():
    from solvers.errors import ProblemError

    t = Tentacle(n_segments=3)
    with pytest.raises(ProblemError, match="step 2"):
        insert(t, Environment(), _moments(t, 2), [[1.0, 2, 3], [1.0, 2], [1, 2, 3]], source=COILS)
    with pytest.raises(ProblemError, match="one command per step"):
        insert(t, Environment(), _moments(t, 2), CURRENTS[:2], source=COILS)


def test_the_field_limit_binds_at_every_link_and_the_plane_reports_what_it_leaves_out():
    from solvers.assessment import assess
    from solvers.fieldload import out_of_plane, strongest_link_fields
    from solvers.result import Metrics

    t = Tentacle(n_segments=3)
    env = Environment()
    mu = _moments(t, 2)
    ins = insert(t, env, mu, CURRENTS, source=COILS)
    strongest = strongest_link_fields(ins.shapes)
    for s, row in zip(ins.shapes, strongest, strict=True):
        norms = np.linalg.norm(s.field_at_links, axis=1)
        assert np.linalg.norm(row) == norms.max()
    # the field is not strongest at the tip at every step: a tip-only check would miss it,
    # and these rows handed to assess make its limit test the per-link one
    tip = np.array([np.linalg.norm(s.field_at_links[-1]) for s in ins.shapes])
    top = np.linalg.norm(strongest, axis=1)
    k = int(np.argmax(top - tip))
    assert top[k] > 1.02 * tip[k]
    metrics = Metrics(
        tip_rms_x=0,
        shape_rms_x=0,
        final_tip_x=0,
        tip_rms=0,
        shape_rms=0,
        final_tip=0,
        residual_norm=0,
        residual_relative=0,
    )
    limit = 0.5 * (top[k] + tip[k])
    over = assess(ins.shapes, strongest, metrics, max_field=limit)
    assert not over.within_field_limit
    # with the limit just above step k's tip field and only step k's rows, only the per-link
    # rows break it
    only_k = [ins.shapes[k]]
    limit_k = 1.01 * tip[k]
    tips_k = np.array([ins.shapes[k].field_at_links[-1]])
    assert assess(only_k, tips_k, metrics, max_field=limit_k).within_field_limit
    assert not assess(only_k, strongest[k : k + 1], metrics, max_field=limit_k).within_field_limit
    # the third coil lies off the plane: its field has a z component at z = 0
    bz, fz = out_of_plane(t, env, mu, COILS, CURRENTS, ins.shapes)
    B_z = COILS.at(CURRENTS[-1], np.column_stack([ins.shapes[-1].centres, np.zeros(3)])).field_t
    assert bz >= np.abs(B_z[:, 2]).max() > 1e-5 and fz > 0
