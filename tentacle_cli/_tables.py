"""Human-readable summaries of results (mm and mT for display; the data stay SI)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from api_schemas import (
    ActuatorSummary,
    Assessment,
    CoilCommand,
    DesignExport,
    DesignResponse,
    PredictedShape,
    RobustnessReport,
    ScenarioSummary,
    ShapeMetrics,
    SimulationResponse,
    StepField,
)

MM = 1e3  # [mm/m]
MT = 1e3  # [mT/T]

# (label, metrics attribute): the paper's Table I rows, then their 2-D forms (docs/metrics.md).
TABLE_I = (
    ("tip RMS, x", "tip_rms_x_m"),
    ("full-shape RMS, x", "shape_rms_x_m"),
    ("final tip, x", "final_tip_x_m"),
    ("tip RMS, 2-D", "tip_rms_m"),
    ("full-shape RMS, 2-D", "shape_rms_m"),
    ("final tip, 2-D", "final_tip_m"),
)


def _mm(value: float | None) -> str:
    return "-" if value is None else f"{value * MM:.3f}"


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f} %"


def improvement(ours: float | None, baseline: float | None) -> float | None:
    """``1 - ours / baseline`` [-] (positive: ours is better), ``None`` if undefined."""
    if ours is None or baseline is None or baseline <= 0:
        return None
    return 1.0 - ours / baseline


def _max_field_mt(fields: Sequence[StepField]) -> float:
    return max((math.hypot(*f.vector_t) for f in fields), default=0.0) * MT


def _events(shapes: Sequence[PredictedShape]) -> str:
    contacts = sorted({s.step for s in shapes if s.contacts})
    snaps = [s.step for s in shapes if s.snap_through]
    unstable = [s.step for s in shapes if not s.stable]
    parts = [
        f"contacts at steps {', '.join(map(str, contacts))}" if contacts else "no contact",
        f"snap-through at steps {', '.join(map(str, snaps))}" if snaps else "no snap-through",
    ]
    if unstable:
        parts.append(f"unstable at steps {', '.join(map(str, unstable))}")
    return ", ".join(parts)


# In 3-D the x-only rows do not exist (null on the wire) and distances are 3-D (DESIGN.md §8)
TABLE_I_3D = tuple((label.replace("2-D", "3-D"), key) for label, key in TABLE_I[3:])


def is_spatial(shapes: Sequence[PredictedShape]) -> bool:
    """A 3-D result: its shapes' points have 3 components."""
    return bool(shapes) and bool(shapes[0].points_m) and len(shapes[0].points_m[0]) == 3


def metrics_table(
    ours: ShapeMetrics, baseline: ShapeMetrics | None, *, spatial: bool = False
) -> list[str]:
    """Table I rows [mm]: shape-forming next to tip-driven, with the improvement."""
    rows = TABLE_I_3D if spatial else TABLE_I
    if baseline is None:
        lines = [f"  {'error vs desired':<24}{'predicted':>12}"]
        lines += [f"  {label + ' [mm]':<24}{_mm(getattr(ours, key)):>12}" for label, key in rows]
        return lines
    lines = [f"  {'error vs desired':<24}{'shape-forming':>15}{'tip-driven':>12}"
             f"{'improvement':>13}"]
    for label, key in rows:
        a, b = getattr(ours, key), getattr(baseline, key)
        lines.append(f"  {label + ' [mm]':<24}{_mm(a):>15}{_mm(b):>12}"
                     f"{_percent(improvement(a, b)):>13}")
    return lines


# (wire name, how the flag reads when it holds): the assessment's flags (docs/wire-format.md)
FLAGS = (
    ("admissible", "admissible"),
    ("follows_path", "follows the path"),
    ("stable", "stable"),
    ("snap_free", "no snap-through"),
    ("contact_free", "contact-free"),
    ("within_field_limit", "within the field limit"),
)


def assessment_lines(assessment: Assessment | None, label: str = "assessment") -> list[str]:
    """The assessment's summary sentence, then its flags (yes/no) and least clearance [mm]."""
    if assessment is None:
        return []
    flags = [f"{key} {'yes' if getattr(assessment, key) else 'NO'}" for key, _ in FLAGS]
    clearance = ("" if assessment.min_clearance_m is None
                 else f", least clearance {assessment.min_clearance_m * MM:.2f} mm")
    return [f"  {label}: {assessment.summary}", f"    {', '.join(flags)}{clearance}"]


def design_table(result: DesignResponse, name: str | None = None) -> str:
    """The summary ``tentacle design`` prints: status, assessment, Table I, baseline,
    warnings."""
    what = f"scenario {name}" if name else "design"
    diag = result.diagnostics
    time_s = f", {diag.solve_time_s:.1f} s" if diag.solve_time_s is not None else ""
    lines = [
        f"{what} {result.id}: {result.status}. {result.message}",
        f"  {diag.starts} start(s), {diag.iterations} iterations{time_s}; "
        f"selected: {diag.selected or '-'}",
        *assessment_lines(result.assessment),
        "",
        *metrics_table(result.metrics, result.baseline.metrics if result.baseline else None,
                       spatial=is_spatial(result.shapes)),
        "",
        f"  shape-forming: max |B| {_max_field_mt(result.fields):.1f} mT, "
        f"{_events(result.shapes)}",
    ]
    if result.baseline is not None:
        verdict = result.baseline.assessment
        admissible = ("" if verdict is None
                      else f", {'admissible' if verdict.admissible else 'not admissible'}")
        lines.append(f"  tip-driven:    max |B| {_max_field_mt(result.baseline.fields):.1f} mT, "
                     f"{_events(result.baseline.shapes)}{admissible}")
        lines.append(f"  full-shape error {_percent(result.baseline.shape_error_reduction)} "
                     "lower than the tip-driven catheter")
    if result.validation is not None:
        v = result.validation
        dev = ("" if v.deviation_rms_m is None
               else f", {v.deviation_rms_m * 1e3:.3f} mm from rigid-link")
        if v.metrics.shape_rms_x_m is None:  # 3-D: no x-only metrics, 3-D distances
            lines.append(f"  rod model:     full-shape RMS {_mm(v.metrics.shape_rms_m)} mm, "
                         f"final tip {_mm(v.metrics.final_tip_m)} mm{dev}")
        else:
            lines.append(f"  rod model:     full-shape RMS x {v.metrics.shape_rms_x_m * 1e3:.3f} "
                         f"mm, final tip x {_mm(v.metrics.final_tip_x_m)} mm{dev}")
    lines += commands_lines(result)
    lines += sheet_lines(result)
    lines += robustness_lines(result.robustness)
    lines += _warnings(result.warnings)
    return "\n".join(lines)


def commands_lines(result: DesignResponse) -> list[str]:
    """What to command per step with a coil or magnet source: currents [A], magnet poses
    [mm] (a table a lab can copy)."""
    commands = result.actuation_commands
    if not commands:
        return []
    lines = ["", "  actuation commands:"]
    for command in commands:
        if isinstance(command, CoilCommand):
            currents = " ".join(f"{i:8.3f}" for i in command.currents_a)
            lines.append(f"    step {command.step:>3}: currents [A] {currents}")
        else:
            poses = "; ".join(
                "(" + ", ".join(f"{v * MM:.1f}" for v in m.position_m) + ") mm, q ["
                + ", ".join(f"{v:.3f}" for v in m.orientation) + "]"
                for m in command.magnets
            )
            lines.append(f"    step {command.step:>3}: magnets {poses}")
    return lines


# (wire name, label, what its parts are per): the tolerances in the order a lab reads them
_TOLERANCES = (
    ("magnetization_angle_rad", "magnetisation angle", "segment"),
    ("remanence_rel", "remanence", "segment"),
    ("young_modulus_rel", "Young's modulus", None),
    ("field_rel", "field magnitude", "step"),
)


def robustness_lines(report: RobustnessReport | None) -> list[str]:
    """The spread over sampled tentacles (docs/robustness.md): tolerances, admissible share
    with its 95 % interval, the error distribution [mm], the failing steps, and which
    tolerance drives the spread (first order)."""
    if report is None:
        return []
    t = report.tolerances
    lo, hi = report.admissible_fraction_interval
    admissible = round(report.admissible_fraction * report.samples)
    against = "desired shapes" if report.reference == "desired" else "nominal shapes"
    lines = [
        "",
        f"robustness: {report.samples} sampled tentacles (remanence +-{100 * t.remanence_rel:g} "
        f"%, Young's modulus +-{100 * t.young_modulus_rel:g} %, magnetisation +-"
        f"{math.degrees(t.magnetization_angle_rad):.1f} deg, field +-{100 * t.field_rel:g} %; "
        f"seed {t.seed})",
        f"  admissible {admissible} of {report.samples} ({_percent(report.admissible_fraction)}; "
        f"95 % interval {_percent(lo)} - {_percent(hi)}); the nominal tentacle "
        f"{'is' if report.nominal_admissible else 'is NOT'} admissible",
        f"  {'error vs ' + against:<28}{'mean':>9}{'p95':>9}{'max':>9}{'nominal':>9}",
        f"  {'full-shape RMS, 2-D [mm]':<28}{_mm(report.shape_rms_m.mean):>9}"
        f"{_mm(report.shape_rms_m.p95):>9}{_mm(report.shape_rms_m.max):>9}"
        f"{_mm(report.nominal_shape_rms_m):>9}",
        f"  {'final tip, 2-D [mm]':<28}{_mm(report.final_tip_m.mean):>9}"
        f"{_mm(report.final_tip_m.p95):>9}{_mm(report.final_tip_m.max):>9}",
    ]
    if report.failures:
        causes = ", ".join(f"step {f.step} {f.cause.replace('_', '-')} {_percent(f.fraction)}"
                           for f in report.failures)
        lines.append(f"  failing: {causes}")
    else:
        lines.append("  failing: none of the samples")
    sens = report.sensitivity
    if sens is not None:
        lines.append(f"  {'sensitivity (first order)':<28}{'RMS [mm]':>9}{'share':>9}"
                     f"{'  most sensitive'}")
        for key, label, per in _TOLERANCES:
            s = getattr(sens, key)
            worst = ""
            parts = [v for v in s.parts_m_per_unit if v is not None]
            if per is not None and parts and max(parts) > 0:
                worst = f"  {per} {int(max(range(len(parts)), key=parts.__getitem__)) + 1}"
            lines.append(f"  {label:<28}{_mm(s.shape_rms_m):>9}{_percent(s.share):>9}{worst}")
    return lines


def sheet_lines(result: DesignResponse) -> list[str]:
    """The fabrication and actuation sheet (docs/export.md): how to magnetise each segment,
    what field to command at each step (A m^2, mT, degrees); z columns in 3-D."""
    sheet = DesignExport.from_design(result)
    spatial = bool(sheet.segments) and sheet.segments[0].mz_a_m2 is not None
    angle = ("unsigned, in 3-D" if spatial else "counter-clockwise")
    lines = [
        "",
        f"magnetisation (segment 1 = tip; angle from the segment's axis, 0 = towards the tip, "
        f"{angle}):",
        f"  {'segment':>7} {'angle [deg]':>12} {'mx [A m^2]':>12} {'my [A m^2]':>12} "
        + (f"{'mz [A m^2]':>12} " if spatial else "") + f"{'|m| [A m^2]':>12}",
    ]
    lines += [
        f"  {r.segment:>7} {r.angle_deg:>12.1f} {r.mx_a_m2:>12.4g} {r.my_a_m2:>12.4g} "
        + (f"{r.mz_a_m2:>12.4g} " if r.mz_a_m2 is not None else "")
        + f"{r.magnitude_a_m2:>12.4g}"
        for r in sheet.segments
    ]
    lines += [
        "",
        "field per insertion step (world frame; angle counter-clockwise from +x"
        + (", of the field's x-y part):" if spatial else "):"),
        f"  {'step':>7} {'|B| [mT]':>12} {'angle [deg]':>12} {'Bx [mT]':>12} {'By [mT]':>12}"
        + (f" {'Bz [mT]':>12}" if spatial else ""),
    ]
    lines += [
        f"  {r.step:>7} {r.magnitude_mt:>12.2f} {r.angle_deg:>12.1f} {r.bx_mt:>12.2f} "
        f"{r.by_mt:>12.2f}" + (f" {r.bz_mt:>12.2f}" if r.bz_mt is not None else "")
        for r in sheet.steps
    ]
    return lines


def _warnings(warnings: Sequence[str]) -> list[str]:
    if not warnings:
        return []
    return ["", "warnings:", *(f"  - {w}" for w in warnings)]


def simulation_table(result: SimulationResponse) -> str:
    """Step by step: field, tip, stability, snap-through, clearance (mm, mT)."""
    fields = {f.step: f for f in result.fields}
    spatial = is_spatial(result.shapes)
    tip_z = f" {'tip z [mm]':>11}" if spatial else ""
    lines = [f"  {'step':>4} {'|B| [mT]':>9} {'tip x [mm]':>11} {'tip y [mm]':>11}{tip_z} "
             f"{'stable':>7} {'snap':>5} {'clearance [mm]':>15} {'contacts':>9}"]
    for shape in result.shapes:
        field = fields.get(shape.step)
        b = f"{math.hypot(*field.vector_t) * MT:.2f}" if field else "-"
        tip = "".join(f" {v * MM:>11.3f}" for v in shape.points_m[-1])
        lines.append(
            f"  {shape.step:>4} {b:>9}{tip} "
            f"{'yes' if shape.stable else 'NO':>7} {'YES' if shape.snap_through else 'no':>5} "
            f"{_mm(shape.min_clearance_m):>15} {len(shape.contacts):>9}"
        )
    if result.metrics is not None:
        lines += ["", *metrics_table(result.metrics, None, spatial=spatial)]
    lines += robustness_lines(result.robustness)
    lines += _warnings(result.warnings)
    return "\n".join(lines)


def scenarios_table(scenarios: Sequence[ScenarioSummary]) -> str:
    lines = [f"{'name':<8}{'segments':>9}{'obstacles':>10}  title"]
    for s in scenarios:
        n = "-" if s.n_segments is None else str(s.n_segments)
        lines.append(f"{s.name:<8}{n:>9}{s.n_obstacles:>10}  {s.title or s.description}")
    return "\n".join(lines)


def actuators_table(actuators: Sequence[ActuatorSummary]) -> str:
    """Name, kind, size (coils or magnets) and description of each built-in actuator."""
    # the name column holds the longest name (eight_coil_large_dipoles is 24 characters)
    w = max([22] + [len(a.name) + 2 for a in actuators])
    lines = [f"{'name':<{w}}{'kind':<19}{'parts':>6}  description"]
    for a in actuators:
        source = a.source
        parts = (len(source.coils) if source.kind == "coils"
                 else len(source.magnets) if source.kind == "permanent_magnets" else 0)
        lines.append(f"{a.name:<{w}}{source.kind:<19}{parts:>6}  {a.description}")
    return "\n".join(lines)
