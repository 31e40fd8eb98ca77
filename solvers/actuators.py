"""Built-in actuators a user can name instead of describing (issue 19 item 4, DESIGN §9).

``builtin()`` maps a name to ``(description, source)``; the geometry is documented in
docs/sources.md ("Built-in actuators"). World coordinates as everywhere: the insertion point
at the origin, the default insertion direction -y, so a tentacle of up to ~0.1 m hangs in the
workspace centred ``WORKSPACE_CENTER_M`` below the insertion point.

* ``"eight_coil"``: eight air-core circular coils on a sphere around a spherical workspace,
  their axes through its centre (the layout of OctoMag-like open systems, Kummer et al.
  2010: four coils in a ring in the horizontal plane through the workspace centre and four
  in a ring tilted 45 degrees above it, rotated by 45 degrees in azimuth, leaving the space
  below and in front open for the patient). Modelled as loops, not iron-core
  electromagnets: the field of each coil is linear in its current, as the published
  calibrations of iron-core systems take it in their linear range.
* ``"eight_coil_dipoles"``: the same coils as calibrated coils, one point dipole per ampere
  each (``N pi a^2`` A m^2 per A at the coil centre), the form published calibrations give.
* ``"dual_magnet"``: two axially magnetised N52 cylinders held by robot arms either side of
  the workspace (the two-magnet arrangement of Pittiglio et al. 2022), each with its
  workspace box and a minimum distance to the tentacle.

``home_commands()`` gives a neutral command per actuator (zero currents; the magnets at the
centres of their boxes, their axes along -x / +x), a start for a design or a demonstration.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .model import FloatArray
from .sources import Coils, DipoleCoil, LoopCoil, Magnet, PermanentMagnets, Source, magnet_poses

__all__ = [
    "COIL_DISTANCE_M",
    "COIL_RADIUS_M",
    "COIL_RESISTANCE_OHM",
    "COIL_TURNS",
    "MAX_CURRENT_A",
    "MAX_POWER_W",
    "WORKSPACE_CENTER_M",
    "WORKSPACE_RADIUS_M",
    "builtin",
    "eight_coil_axes",
    "home_commands",
]

WORKSPACE_CENTER_M = (0.0, -0.05, 0.0)  # [m] 50 mm below the insertion point, along -y
WORKSPACE_RADIUS_M = 0.06  # [m] the sphere the coils leave free
COIL_RADIUS_M = 0.05  # [m] mean winding radius
COIL_DISTANCE_M = 0.15  # [m] workspace centre to the coil's centre (its winding plane)
COIL_TURNS = 1000
# copper, 1.5 mm^2 wire: 1000 turns of 0.314 m, rho_Cu 1.72e-8 ohm m -> 3.6 ohm
COIL_RESISTANCE_OHM = 3.6
MAX_CURRENT_A = 20.0
MAX_POWER_W = 6000.0  # [W] all coils together (a 20 A coil dissipates 1.44 kW)

MAGNET_DIAMETER_M = 0.04
MAGNET_HEIGHT_M = 0.04
MAGNET_REMANENCE_T = 1.44  # N52
MAGNET_MIN_DISTANCE_M = 0.02  # [m] magnet surface to tentacle surface


def eight_coil_axes() -> FloatArray:
    """Unit vectors (8, 3) from the workspace centre to each coil centre: four in the
    horizontal plane (the x-z plane, y the vertical), at azimuth 0, 90, 180, 270 degrees,
    four 45 degrees above it (towards +y, the introducer's side) at azimuth 45, 135, 225, 315.
    """
    out = []
    for k in range(4):
        a = math.radians(90.0 * k)
        out.append((math.cos(a), 0.0, math.sin(a)))
    for k in range(4):
        a = math.radians(45.0 + 90.0 * k)
        e = math.radians(45.0)
        out.append((math.cos(e) * math.cos(a), math.sin(e), math.cos(e) * math.sin(a)))
    return np.array(out)


def _eight_coil_loops() -> list[LoopCoil]:
    c0 = np.asarray(WORKSPACE_CENTER_M)
    coils = []
    for u in eight_coil_axes():
        centre = c0 + COIL_DISTANCE_M * u
        coils.append(
            LoopCoil(
                center_m=tuple(float(v) for v in centre),  # type: ignore[arg-type]
                # a positive current makes a field pointing into the workspace
                normal=tuple(float(v) for v in -u),  # type: ignore[arg-type]
                radius_m=COIL_RADIUS_M,
                turns=COIL_TURNS,
                resistance_ohm=COIL_RESISTANCE_OHM,
            )
        )
    return coils


def _eight_coil_dipoles() -> list[DipoleCoil]:
    moment = COIL_TURNS * math.pi * COIL_RADIUS_M**2  # [A m^2 per A]
    out = []
    for loop in _eight_coil_loops():
        n = np.asarray(loop.normal)
        out.append(
            DipoleCoil(
                dipoles=((loop.center_m, tuple(float(v) for v in moment * n)),),  # type: ignore[arg-type]
                resistance_ohm=COIL_RESISTANCE_OHM,
            )
        )
    return out


def _magnets() -> list[Magnet]:
    cx, cy, cz = WORKSPACE_CENTER_M
    out = []
    for side in (1.0, -1.0):
        lo = (cx + side * 0.09, cy - 0.1, cz - 0.1)
        hi = (cx + side * 0.25, cy + 0.1, cz + 0.1)
        out.append(
            Magnet(
                shape="cylinder",
                dimensions_m=(MAGNET_DIAMETER_M, MAGNET_HEIGHT_M),
                remanence_t=MAGNET_REMANENCE_T,
                workspace_min_m=tuple(min(a, b) for a, b in zip(lo, hi, strict=True)),  # type: ignore[arg-type]
                workspace_max_m=tuple(max(a, b) for a, b in zip(lo, hi, strict=True)),  # type: ignore[arg-type]
                min_distance_m=MAGNET_MIN_DISTANCE_M,
            )
        )
    return out


@lru_cache(maxsize=1)
def builtin() -> dict[str, tuple[str, Source]]:
    """The built-in actuators: name -> (one-line description, source)."""
    return {
        "eight_coil": (
            f"eight air-core coils ({COIL_TURNS} turns, radius {COIL_RADIUS_M * 1e3:.0f} mm, "
            f"{COIL_RESISTANCE_OHM} ohm) {COIL_DISTANCE_M * 1e3:.0f} mm from the centre of a "
            f"{WORKSPACE_RADIUS_M * 1e3:.0f} mm spherical workspace, OctoMag-like layout (four "
            f"in a horizontal ring, four 45 degrees above, offset 45 degrees); "
            f"|I| <= {MAX_CURRENT_A:.0f} A, {MAX_POWER_W:.0f} W in all",
            Coils(_eight_coil_loops(), max_current_a=MAX_CURRENT_A, max_power_w=MAX_POWER_W),
        ),
        "eight_coil_dipoles": (
            "the eight_coil system as a calibration: one point dipole per ampere per coil",
            Coils(_eight_coil_dipoles(), max_current_a=MAX_CURRENT_A, max_power_w=MAX_POWER_W),
        ),
        "dual_magnet": (
            f"two arm-held N52 cylinders ({MAGNET_DIAMETER_M * 1e3:.0f} x "
            f"{MAGNET_HEIGHT_M * 1e3:.0f} mm, {MAGNET_REMANENCE_T} T) either side of the "
            f"workspace (x > 0 and x < 0, boxes 160 x 200 x 200 mm), surfaces at least "
            f"{MAGNET_MIN_DISTANCE_M * 1e3:.0f} mm from the tentacle",
            PermanentMagnets(_magnets()),
        ),
    }


def home_commands() -> dict[str, FloatArray]:
    """A neutral command per built-in actuator (see the module docstring)."""
    srcs = builtin()
    out: dict[str, FloatArray] = {}
    for name, (_, src) in srcs.items():
        if isinstance(src, Coils):
            out[name] = np.zeros(src.n_coils)
        else:
            assert isinstance(src, PermanentMagnets)
            pos, quat = [], []
            for m in src.magnets:
                lo, hi = np.asarray(m.workspace_min_m), np.asarray(m.workspace_max_m)
                centre = 0.5 * (lo + hi)
                pos.append(centre)
                # both magnets' +z axes along -x (the rotation by -90 degrees about y):
                # on their common axis the two dipole fields add, along -x
                half = math.sqrt(0.5)
                quat.append([half, 0.0, -half, 0.0])
            out[name] = magnet_poses(np.array(pos), np.array(quat))
    return out
