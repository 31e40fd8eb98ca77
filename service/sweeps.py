"""A sweep request expanded into its design requests, each validated as ``POST /v1/designs``
would validate it.

Items are the Cartesian product of ``paths`` (outermost, when given) and the grid's value
lists in the order of the grid's keys. A grid key is a dotted path of wire names into the
design request; setting it replaces whatever the base holds there (a whole object too:
``"magnetization": [{"mode": "axial"}, {"mode": "optimize"}]``). A key that names nothing,
or a value the contract rejects, is a 422 that names the key and the value's index.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from typing import Any

import pydantic

from api_schemas import DesignRequest, FieldError, SweepRequest
from service import convert
from service.limits import check_limits
from service.problems import INVALID_REQUEST, LIMIT_EXCEEDED, ProblemException, clean_location
from service.settings import Settings
from service.store import request_hash

_MAX_REPORTED = 20  # field errors listed in one 422


@dataclass(frozen=True, slots=True)
class SweepEntry:
    """One item: its grid values, its design request, and that request's canonical JSON."""

    parameters: dict[str, Any]
    body: DesignRequest
    canonical: str
    digest: str


def _parts(key: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in key.split(".")]


def _assign(target: dict[str, Any], key: str, value: Any) -> str | None:
    """Set ``target[dotted key] = value``; the reason if the key names nothing there."""
    parts = _parts(key)
    node: Any = target
    for depth, part in enumerate(parts[:-1]):
        where = ".".join(map(str, parts[: depth + 1]))
        in_dict = isinstance(node, dict) and isinstance(part, str) and part in node
        in_list = isinstance(node, list) and isinstance(part, int) and part < len(node)
        if in_dict or in_list:
            node = node[part]
        else:
            return f"the design request has no {where!r}"
    last = parts[-1]
    if isinstance(node, dict) and isinstance(last, str):
        node[last] = value  # an unknown name is left to the contract: extra fields are errors
    elif isinstance(node, list) and isinstance(last, int) and last < len(node):
        node[last] = value
    else:
        return f"the design request has no {key!r}"
    return None


def _grid_error(key: str, reason: str) -> ProblemException:
    error = FieldError(loc=["body", "grid", key], msg=reason, type="invalid_grid_key")
    return ProblemException(422, type=INVALID_REQUEST, title="Invalid request",
                            detail=f"grid.{key}: {reason}", errors=[error])


def _locate(
    loc: list[str | int], keys: list[str], indices: tuple[int, ...], path_index: int | None
) -> list[str | int]:
    """Where an item's error comes from: a grid value, one of ``paths``, or the base."""
    for key, index in zip(keys, indices, strict=True):
        parts = _parts(key)
        if loc[: len(parts)] == parts:
            return ["body", "grid", key, index, *loc[len(parts):]]
    if path_index is not None and loc[:1] == ["path"]:
        return ["body", "paths", path_index, *loc[1:]]
    return ["body", "base", *loc]


def expand(request: SweepRequest, settings: Settings) -> list[SweepEntry]:
    """Every item of the sweep, validated. Raises ProblemException (422) naming the grid
    key, path or base field at fault, or when the items exceed ``max_sweep_items``."""
    keys = list(request.grid)
    values = [request.grid[k] for k in keys]
    paths = request.paths
    total = math.prod(len(v) for v in values) * (len(paths) if paths is not None else 1)
    if total > settings.max_sweep_items:
        raise ProblemException(
            422,
            type=LIMIT_EXCEEDED,
            title="Server limit exceeded",
            detail=f"the sweep has {total} items; at most {settings.max_sweep_items} on this "
            "server",
            errors=[FieldError(loc=["body", "grid"], type="limit_exceeded",
                               msg=f"at most {settings.max_sweep_items} items on this server")],
        )
    base = request.base.model_dump(mode="json")
    if request.base.path is None:
        # the paths decide each item's dimension (DESIGN.md §8): leave the environment's
        # defaults to it, or a 3-D path would meet the planar defaults as a mixed request
        for name in ("gravity_m_per_s2", "insertion_direction"):
            if (name not in request.base.environment.model_fields_set
                    and f"environment.{name}" not in keys):
                base["environment"].pop(name)
    base_json = json.dumps(base)
    path_dumps = [p.model_dump(mode="json") for p in paths] if paths is not None else [None]
    # a key that names nothing in the base is wrong for every item: say so once
    for key in keys:
        reason = _assign(json.loads(base_json), key, values[keys.index(key)][0])
        if reason is not None:
            raise _grid_error(key, reason)

    entries: list[SweepEntry] = []
    errors: list[FieldError] = []
    for path_index, path in enumerate(path_dumps):
        for indices in itertools.product(*(range(len(v)) for v in values)):
            item = json.loads(base_json)
            parameters: dict[str, Any] = {}
            if path is not None:
                item["path"] = path
                parameters["path"] = path_index
            for key, vals, i in zip(keys, values, indices, strict=True):
                _assign(item, key, vals[i])
                parameters[key] = vals[i]
            where = None if path is None else path_index
            try:
                body = DesignRequest.model_validate_json(json.dumps(item))
                check_limits(body, settings)
                # a physically impossible item (a path shorter than a segment) fails now,
                # not as a job later
                convert.to_problem(body, max_segments=settings.max_segments,
                                   max_links=settings.max_links)
            except pydantic.ValidationError as exc:
                found = [FieldError(loc=["body", *clean_location(e["loc"])], msg=str(e["msg"]),
                                    type=str(e["type"])) for e in exc.errors()]
            except ProblemException as exc:  # over a server limit, or no physical problem
                found = exc.errors or [FieldError(loc=["body"], msg=exc.detail or exc.title,
                                                  type="invalid_problem")]
            else:
                found = []
            if found:
                for e in found:
                    loc = _locate(list(e.loc[1:]), keys, indices, where)
                    msg = e.msg if loc[1] != "base" else f"{e.msg} (item {parameters})"
                    errors.append(FieldError(loc=loc, msg=msg, type=e.type))
                if len(errors) >= _MAX_REPORTED:
                    break
                continue
            # as POST /v1/designs: display-only fields (solver.history) left out
            canonical = convert.canonical_request(body)
            entries.append(SweepEntry(parameters, body, canonical, request_hash(canonical)))
        if len(errors) >= _MAX_REPORTED:
            break
    if errors:
        # an invalid grid value fails every item that has it: report it once
        errors = list({(tuple(map(str, e.loc)), e.msg): e for e in errors}.values())
        first = errors[0]
        raise ProblemException(
            422,
            type=INVALID_REQUEST,
            title="Invalid request",
            detail=f"{len(errors)}{'+' if len(errors) >= _MAX_REPORTED else ''} invalid "
            f"sweep item field(s); first: {'.'.join(map(str, first.loc[1:]))}: {first.msg}",
            errors=errors[:_MAX_REPORTED],
        )
    return entries
