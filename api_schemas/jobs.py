"""Asynchronous designs and sweeps (DESIGN.md §7): jobs, sweep requests and their states.

``POST /v1/designs`` with ``Prefer: respond-async`` answers ``202`` with :class:`Accepted`
and ``Location: /v1/jobs/{id}``; ``GET /v1/jobs/{id}`` is a :class:`Job`. ``POST /v1/sweeps``
takes a :class:`SweepRequest` and answers :class:`Accepted` (``Location: /v1/sweeps/{id}``);
``GET /v1/sweeps/{id}`` is a :class:`Sweep`, whose items are the designs of the grid.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    Field,
    JsonValue,
    StringConstraints,
    WithJsonSchema,
    model_validator,
)

from ._base import RequestModel, ResponseModel
from .requests import DesignRequest, PathSpec
from .responses import Problem

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
"""``queued`` (waiting for a worker), ``running``, and the final states ``succeeded``
(``design_href`` is set), ``failed`` (``problem`` says why) and ``cancelled``."""

MAX_GRID_KEYS = 16
MAX_GRID_VALUES = 1000
MAX_SWEEP_PATHS = 1000

# a dotted path of wire names into a DesignRequest: "tentacle.n_segments", "obstacles.0.radius_m"
GridKey = Annotated[
    str,
    StringConstraints(
        pattern=r"^[A-Za-z_][A-Za-z0-9_]*(\.([A-Za-z_][A-Za-z0-9_]*|[0-9]+))*$", max_length=200
    ),
]


# One value of a grid key: any JSON value, documented inline as ``{}`` (what pydantic's
# JsonValue component is) rather than by reference. Schemathesis's negative generation cannot
# always negate a referenced "anything" inside the bundled request schema and fails to
# generate ("Cannot generate an array with 1 demanded elements", about 1 run in 10).
GridValue = Annotated[JsonValue, WithJsonSchema({})]

# a share of the work, rounded to 0.1 %: sums of fractions read 0.7000000000000001 otherwise
Share = Annotated[
    float,
    AfterValidator(lambda share: round(share, 3)),
    Field(ge=0.0, le=1.0, description="Share of the work done [-], to 0.001"),
]


class Accepted(ResponseModel):
    """``202``: the work was accepted; poll ``href`` (also in ``Location``) for its state."""

    id: str = Field(description="Job or sweep id")
    state: JobState
    href: str = Field(description="Path of the job or sweep")


class Job(ResponseModel):
    """``GET /v1/jobs/{id}``: one asynchronous design."""

    id: str
    state: JobState
    progress: Share
    design_href: str | None = Field(
        default=None, description="Path of the stored design, once succeeded"
    )
    problem: Problem | None = Field(
        default=None, description="Why it failed (RFC 9457 problem document), once failed"
    )
    created_at: datetime = Field(description="When the job was accepted (UTC)")
    updated_at: datetime = Field(description="Its last change of state or progress (UTC)")
    attempts: int = Field(
        default=0, description="Times it was started: 2 after a lost worker's retry [-]"
    )
    sweep_href: str | None = Field(default=None, description="The sweep it belongs to, if any")


class SweepBase(DesignRequest):
    """A design request whose ``path`` may be left out when the sweep gives ``paths``."""

    path: PathSpec | None = None  # type: ignore[assignment]


class SweepRequest(RequestModel):
    """``POST /v1/sweeps``: one design per combination of the grid's values (and path).

    Each grid key is a dotted path of wire names into the design request
    (``"tentacle.n_segments"``, ``"actuation.max_field_t"``, ``"obstacles.0.radius_m"``);
    its list holds the values to try. Every combination, with each of ``paths`` if given
    (each replaces ``base.path``), must be a valid design request. The server caps the
    number of items.
    """

    base: SweepBase
    grid: Annotated[
        dict[GridKey, Annotated[list[GridValue], Field(min_length=1, max_length=MAX_GRID_VALUES)]],
        Field(max_length=MAX_GRID_KEYS, description="Dotted parameter path -> values to try"),
    ] = Field(default_factory=dict)
    paths: Annotated[
        list[PathSpec] | None,
        Field(min_length=1, max_length=MAX_SWEEP_PATHS,
              description="Desired paths to try, each replacing base.path"),
    ] = None

    @model_validator(mode="after")
    def _check_path(self) -> SweepRequest:
        if self.base.path is None and self.paths is None:
            raise ValueError("give base.path or paths")
        if self.paths is not None and any(
            k == "path" or k.startswith("path.") for k in self.grid
        ):
            raise ValueError("paths and a grid key under 'path' would both set the path")
        return self


class SweepItem(ResponseModel):
    """One design of a sweep: its parameters and, once solved, how good it is."""

    parameters: dict[str, JsonValue] = Field(
        description="The grid values of this item (and 'path': its index into paths)"
    )
    state: JobState
    job_href: str = Field(description="The item's job")
    design_href: str | None = Field(default=None, description="The stored design, once solved")
    shape_rms_m: float | None = Field(
        default=None, description="Full-shape RMS error (2-D) of the design [m]"
    )
    admissible: bool | None = Field(
        default=None, description="The design's assessment.admissible, once solved"
    )
    problem: Problem | None = Field(default=None, description="Why the item failed")


class Sweep(ResponseModel):
    """``GET /v1/sweeps/{id}``: state and the items so far (they fill in while it runs)."""

    id: str
    state: JobState = Field(
        description="succeeded once every item has finished (items may have failed: see "
        "their state); failed only if every item failed"
    )
    progress: Share
    total: int = Field(description="Number of items [-]")
    done: int = Field(description="Items finished: succeeded, failed or cancelled [-]")
    created_at: datetime
    items: list[SweepItem]
