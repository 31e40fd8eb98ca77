"""Built-in scenarios: ready design requests (docs/wire-format.md).

Each file is a design request body plus three metadata keys (``name``, ``title``,
``description``), built by ``scripts/make_scenarios.py``. A-D are the paper's four obstacle
settings; the paper gives no coordinates, so they are 4 x 14 mm paths with |q| <= 15
degrees threading between circular obstacles, and on A the tip-driven catheter touches an
obstacle, as in the paper's Fig. 2. E is a curved lumen (two walls) of 8 segments with a
tight passage, at 12 mT.
"""

from __future__ import annotations

import json
from importlib import resources

from solvers.errors import ProblemError


def list_scenarios() -> list[str]:
    """Names of the built-in scenarios, sorted."""
    files = resources.files(__name__)
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".json"))


def load_scenario(name: str) -> dict[str, object]:
    """The scenario as a dict (request keys plus name/title/description).

    Raises ProblemError (location ``("scenario",)``) for an unknown name.
    """
    if name not in list_scenarios():
        raise ProblemError(
            f"unknown scenario {name!r}; built-in scenarios: {', '.join(list_scenarios())}",
            ("scenario",),
        )
    text = resources.files(__name__).joinpath(f"{name}.json").read_text(encoding="utf-8")
    return dict(json.loads(text))
