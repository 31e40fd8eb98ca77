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
* ``"eight_coil_large"`` (and ``"eight_coil_large_dipoles"``): the same layout at clinical
  scale for tentacles of up to ~0.2 m, every length of ``"eight_coil"`` doubled about the
  insertion point (the workspace centre 0.1 m below it, radius 0.12 m, coils of 0.1 m at
  0.3 m), the wire's cross-section four times and the peak current 2.25 times the small
  system's, the power limit twice (``LARGE_*`` constants).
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
    "LARGE_COIL_DISTANCE_M",
    "LARGE_COIL_RADIUS_M",
    "LARGE_COIL_RESISTANCE_OHM",
    "LARGE_COIL_TURNS",
    "LARGE_MAX_CURRENT_A",
    "LARGE_MAX_POWER_W",
    "LARGE_WORKSPACE_CENTER_M",
    "LARGE_WORKSPACE_RADIUS_M",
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

# eight_coil_large: eight_coil with every length doubled about the insertion point, so a
# tentacle of up to 0.2 m hanging along -y spans what a 0.1 m one spans in eight_coil: its
# straight tip 0.1 m from the centre (20 mm inside the sphere), the insertion point as far
# above it, and the coils as far outside it relative to its size (2.5 radii)
LARGE_WORKSPACE_CENTER_M = (0.0, -0.1, 0.0)  # [m] 100 mm below the insertion point
LARGE_WORKSPACE_RADIUS_M = 0.12  # [m]
LARGE_COIL_RADIUS_M = 0.1  # [m] mean winding radius
LARGE_COIL_DISTANCE_M = 0.3  # [m] workspace centre to the coil's centre
LARGE_COIL_TURNS = 1000
# copper, 6 mm^2 wire (a standard size, 4x eight_coil's cross-section as the lengths double):
# 1000 turns of 0.628 m, rho_Cu 1.72e-8 ohm m -> 1.80 ohm; a winding of 6000 mm^2 of copper,
# ~100 x 100 mm at a 0.6 fill, 34 kg of copper per coil
LARGE_COIL_RESISTANCE_OHM = 1.8
# the field per ampere-turn halves with the doubled size, so 40 A would give eight_coil's
# centre field at 20 A; 45 A (7.5 A/mm^2 in a water-cooled winding; eight_coil runs at
# 13 A/mm^2) lets the least-power currents of 20 mT in any direction at the centre (42.8 A
# at most) within the box, which eight_coil's 20 A does not (21.4 A)
LARGE_MAX_CURRENT_A = 45.0
# [W] all coils together, twice eight_coil's: the same centre field takes twice the
# ampere-turns, and P = (N I)^2 rho l / (N A) with l 2x and A 4x then doubles (a 45 A coil
# dissipates 3.6 kW; 20 mT at the centre takes 6.1-9.1 kW with the least-power currents)
LARGE_MAX_POWER_W = 12000.0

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


def _eight_coil_loops(large: bool = False) -> list[LoopCoil]:
    """The eight coils of ``eight_coil`` (``large``: of ``eight_coil_large``)."""
    c0 = np.asarray(LARGE_WORKSPACE_CENTER_M if large else WORKSPACE_CENTER_M)
    distance = LARGE_COIL_DISTANCE_M if large else COIL_DISTANCE_M
    coils = []
    for u in eight_coil_axes():
        centre = c0 + distance * u
        coils.append(
            LoopCoil(
                center_m=tuple(float(v) for v in centre),  # type: ignore[arg-type]
                # a positive current makes a field pointing into the workspace
                normal=tuple(float(v) for v in -u),  # type: ignore[arg-type]
                radius_m=LARGE_COIL_RADIUS_M if large else COIL_RADIUS_M,
                turns=LARGE_COIL_TURNS if large else COIL_TURNS,
                resistance_ohm=LARGE_COIL_RESISTANCE_OHM if large else COIL_RESISTANCE_OHM,
            )
        )
    return coils


def _eight_coil_dipoles(large: bool = False) -> list[DipoleCoil]:
    out = []
    for loop in _eight_coil_loops(large):
        moment = loop.turns * math.pi * loop.radius_m**2  # [A m^2 per A]
        n = np.asarray(loop.normal)
        out.append(
            DipoleCoil(
                dipoles=((loop.center_m, tuple(float(v) for v in moment * n)),),  # type: ignore[arg-type]
                resistance_ohm=loop.resistance_ohm,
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
        "eight_coil_large": (
            f"eight_coil at clinical scale, for tentacles of up to 0.2 m: eight air-core coils "
            f"({LARGE_COIL_TURNS} turns, radius {LARGE_COIL_RADIUS_M * 1e3:.0f} mm, "
            f"{LARGE_COIL_RESISTANCE_OHM} ohm) {LARGE_COIL_DISTANCE_M * 1e3:.0f} mm from the "
            f"centre of a {LARGE_WORKSPACE_RADIUS_M * 1e3:.0f} mm spherical workspace centred "
            f"{-LARGE_WORKSPACE_CENTER_M[1] * 1e3:.0f} mm below the insertion point, the same "
            f"layout; |I| <= {LARGE_MAX_CURRENT_A:.0f} A, {LARGE_MAX_POWER_W:.0f} W in all",
            Coils(
                _eight_coil_loops(large=True),
                max_current_a=LARGE_MAX_CURRENT_A,
                max_power_w=LARGE_MAX_POWER_W,
            ),
        ),
        "eight_coil_large_dipoles": (
            "the eight_coil_large system as a calibration: one point dipole per ampere per coil",
            Coils(
                _eight_coil_dipoles(large=True),
                max_current_a=LARGE_MAX_CURRENT_A,
                max_power_w=LARGE_MAX_POWER_W,
            ),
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
