"""User-facing words: what a design says about itself speaks of the tentacle, not the optimiser.

Scans the status message, the assessment summaries (the design's, the baseline's and every
candidate's), the warnings and the candidate labels that the built-in scenarios produce,
every status message template and every stop reason the design loop can give (read from its
source, so a branch the scenarios do not reach is scanned too), for optimiser jargon. Also
checks that advice follows from the design: a stronger field is suggested only when the
design sits at its field limit.
"""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import numpy as np
import pytest

import solvers
from service import convert
from solvers.assessment import assess
from solvers.design import design
from solvers.problem import DesignOptions
from solvers.result import _MESSAGES, Contact, Metrics, Shape

JARGON = re.compile(
    r"\bmerit\b|trust[ -]?(radius|region)|model decrease|\bstationary\b|\bSCP\b|subproblem|"
    r"unit-radius|end-?game|\bconvex\b|\bHessian\b|\biterate\b|\bgauge\b|\bDPP\b|"
    r"reached_shape|torque phase|\|q\|",
    re.IGNORECASE,
)

SOLVERS = Path(solvers.__file__).parent


def _jargon(texts: list[str]) -> list[tuple[str, str]]:
    return [(m.group(0), t) for t in texts for m in [JARGON.search(t)] if m]


@pytest.fixture(scope="module")
def scenario_texts() -> dict[str, list[str]]:
    out = {}
    for name in convert.scenario_names():
        request = convert.load_scenario(name).request
        problem = convert.to_problem(request, max_segments=64)
        res = design(problem, DesignOptions(starts=2, seed=0, time_limit_s=30))
        texts = [res.message, res.selected, *res.warnings, *problem.desired.notes]
        texts += [c.label for c in res.candidates]
        texts += [c.assessment.summary for c in res.candidates if c.assessment]
        if res.assessment:
            texts.append(res.assessment.summary)
        if res.baseline is not None and res.baseline.assessment is not None:
            texts.append(res.baseline.assessment.summary)
        out[name] = texts
    return out


def test_scenario_messages_speak_of_the_tentacle(scenario_texts: dict[str, list[str]]) -> None:
    assert len(scenario_texts) >= 5
    for name, texts in scenario_texts.items():
        assert not _jargon(texts), (name, _jargon(texts))


def test_candidates_are_named_by_what_they_are(scenario_texts: dict[str, list[str]]) -> None:
    for texts in scenario_texts.values():
        labels = [t for t in texts if t.startswith(("tip-driven", "start "))]
        tip = [t for t in labels if t.startswith("tip-driven")]
        assert tip and all(t != "tip-driven" for t in tip)  # always says which catheter
        starts = sorted({int(t.split()[1]) for t in labels if t.startswith("start ")})
        assert starts and starts[0] == 1  # counted as a person counts them


def _strings(node: ast.AST) -> list[str]:
    return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant)
            and isinstance(n.value, str)]


def _user_strings() -> list[str]:
    """Every string the design loop gives as a stop reason (an assignment to ``reason``) and
    every label and detail the design builds from them."""
    out = []
    for node in ast.walk(ast.parse((SOLVERS / "scp.py").read_text(encoding="utf-8"))):
        if isinstance(node, ast.Assign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names = {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
            if "reason" in names:
                out += _strings(node.value)
    tree = ast.parse((SOLVERS / "design.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name in ("_status", "_start_label"):
            body = node.body[1:] if ast.get_docstring(node) else node.body
            out += [t for stmt in body for t in _strings(stmt)]
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and (t.id.startswith("TIP_") or t.id == "_PHASE_WORDS")
            for t in node.targets
        ):
            value = node.value  # the phase names (keys) are the log's; the words are values
            parts = value.values if isinstance(value, ast.Dict) else [value]
            out += [t for part in parts if part is not None for t in _strings(part)]
    return out


def test_every_status_message_and_stop_reason_is_plain() -> None:
    texts = [*_MESSAGES.values(), *_user_strings()]
    assert any("no small change improves" in t for t in texts)  # the scan sees the reasons
    assert any("least-squares fields" in t for t in texts)  # and the labels
    assert not _jargon(texts), _jargon(texts)


# ------------------------------------------------------------------------- advice
def _shape(step: int, *, stable: bool = True, clearance: float = math.inf) -> Shape:
    contacts = (Contact(obstacle=1, link=1, clearance=clearance),) if clearance < 0 else ()
    return Shape(step=step, joint_angles=np.zeros(step), points=np.zeros((step + 1, 2)),
                 stable=stable, min_hessian_eigenvalue=1e-4 if stable else -1e-4,
                 snap_through=False, min_clearance=clearance, contacts=contacts)


def _metrics(rms: float) -> Metrics:
    return Metrics(tip_rms_x=rms, shape_rms_x=rms, final_tip_x=rms, tip_rms=rms,
                   shape_rms=rms, final_tip=rms, residual_norm=0.0, residual_relative=0.0)


B_MAX = 0.02


@pytest.mark.parametrize("peak", [0.5 * B_MAX, B_MAX])
def test_stronger_field_is_advised_only_at_the_field_limit(peak: float) -> None:
    fields = np.array([[0.0, 0.001], [peak, 0.0]])
    at_limit = peak >= 0.99 * B_MAX
    off_path = assess([_shape(1), _shape(2)], fields, _metrics(3e-4), max_field=B_MAX)
    unstable = assess([_shape(1), _shape(2, stable=False)], fields, _metrics(3e-4),
                      max_field=B_MAX)
    touching = assess([_shape(1), _shape(2, clearance=-2e-4)], fields, _metrics(3e-4),
                      max_field=B_MAX)
    assert off_path.admissible and not unstable.admissible and not touching.admissible
    for a in (off_path, unstable, touching):
        assert ("stronger field" in a.summary) is at_limit, a.summary
        assert not _jargon([a.summary])
    assert "0.30 mm off the path" in off_path.summary
    assert "step(s) 2" in unstable.summary and "not stable" in unstable.summary
    assert "overlaps obstacles[1] by 0.20 mm" in touching.summary


def test_progress_on_the_wire_reads_as_a_share() -> None:
    import json

    from api_schemas import Job

    # the shares the design reports (0.05 + 0.5 (s + 1) / starts, ...) are float sums
    for share in (0.1 + 0.6, 0.05 + 0.5 * 3 / 7, 0.55 + 0.3 * 1 / 3):
        job = Job.model_validate({"id": "j", "state": "running", "progress": share,
                                  "created_at": "2026-01-01T00:00:00Z",
                                  "updated_at": "2026-01-01T00:00:00Z"})
        text = json.dumps(json.loads(job.model_dump_json())["progress"])
        assert len(text.split(".")[-1]) <= 3, text
        assert job.progress == pytest.approx(share, abs=5e-4)
