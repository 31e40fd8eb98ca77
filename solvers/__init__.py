"""Pure numerical core: the tentacle model, forward insertion, SCP design (no web code).

SI units throughout (m, rad, T, A m^2, N m, kg). Segment 1 is the tip (row 0 of every
per-segment array); field row k-1 is applied at insertion step k. See DESIGN.md.
"""

from .design import DesignOptions, DesignProblem, design, least_squares_fields, simulate_design
from .errors import ProblemError, SubproblemSolveError
from .forward import ForwardOptions, simulate
from .metrics import compute_metrics, paper_residual
from .model import (
    Environment,
    Material,
    StepModel,
    StiffnessRule,
    Tentacle,
    axial_magnetization,
    magnetization_angles,
)
from .path import DesiredPath, Obstacle, clearance, desired_from_angles, desired_from_points
from .refine import RodEvaluation, RodReachedShapeResidual, evaluate_on_rod, refine_on_rod
from .result import Candidate, Contact, DesignResult, DesignStatus, IterationRecord, Metrics, Shape
from .scenarios import list_scenarios, load_scenario
from .subproblem import Backend

__all__ = [
    "Backend",
    "Candidate",
    "Contact",
    "DesignOptions",
    "DesignProblem",
    "DesignResult",
    "DesignStatus",
    "DesiredPath",
    "Environment",
    "ForwardOptions",
    "IterationRecord",
    "Material",
    "Metrics",
    "Obstacle",
    "ProblemError",
    "RodEvaluation",
    "RodReachedShapeResidual",
    "Shape",
    "StepModel",
    "StiffnessRule",
    "SubproblemSolveError",
    "Tentacle",
    "axial_magnetization",
    "clearance",
    "compute_metrics",
    "design",
    "desired_from_angles",
    "desired_from_points",
    "evaluate_on_rod",
    "least_squares_fields",
    "list_scenarios",
    "load_scenario",
    "magnetization_angles",
    "paper_residual",
    "refine_on_rod",
    "simulate",
    "simulate_design",
]
