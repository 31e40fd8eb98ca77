"""Pure numerical core: the tentacle model, forward insertion, SCP design (no web code).

SI units throughout (m, rad, T, A m^2, N m, kg). Segment 1 is the tip (row 0 of every
per-segment array); field row k-1 is applied at insertion step k. See docs/model.md.
"""

from .assessment import FOLLOW_TOLERANCE, assess
from .chain import Chain, StepModel
from .design import design, least_squares_fields, simulate_design
from .errors import OutOfTime, ProblemError, SubproblemSolveError
from .forward import ForwardOptions, insert, simulate
from .geometry import Lumen, Sphere, SurfaceMesh, Tube, tube_mesh
from .metrics import compute_metrics, paper_residual
from .model import (
    Environment,
    Material,
    StiffnessRule,
    Tentacle,
    axial_magnetization,
    magnetization_angles,
)
from .path import (
    DesiredPath,
    NearestPair,
    Obstacle,
    Wall,
    clearance,
    desired_from_angles,
    desired_from_points,
    nearest_pairs,
    obstacle_clearances,
)
from .problem import DesignOptions, DesignProblem
from .result import (
    Assessment,
    Candidate,
    Contact,
    DesignResult,
    DesignStatus,
    IterationRecord,
    Metrics,
    Shape,
)
from .scenarios import list_scenarios, load_scenario
from .subproblem import Backend

__all__ = [
    "FOLLOW_TOLERANCE",
    "Assessment",
    "Backend",
    "Candidate",
    "Chain",
    "Contact",
    "DesignOptions",
    "DesignProblem",
    "DesignResult",
    "DesignStatus",
    "DesiredPath",
    "Environment",
    "ForwardOptions",
    "IterationRecord",
    "Lumen",
    "Material",
    "Metrics",
    "NearestPair",
    "Obstacle",
    "OutOfTime",
    "ProblemError",
    "Shape",
    "Sphere",
    "StepModel",
    "StiffnessRule",
    "SubproblemSolveError",
    "SurfaceMesh",
    "Tentacle",
    "Tube",
    "Wall",
    "assess",
    "axial_magnetization",
    "clearance",
    "compute_metrics",
    "design",
    "desired_from_angles",
    "desired_from_points",
    "insert",
    "least_squares_fields",
    "list_scenarios",
    "load_scenario",
    "magnetization_angles",
    "nearest_pairs",
    "obstacle_clearances",
    "paper_residual",
    "simulate",
    "simulate_design",
    "tube_mesh",
]
