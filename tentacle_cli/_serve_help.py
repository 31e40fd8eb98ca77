"""``tentacle serve --help``: the service's settings, generated from ``service.settings``.

The names, defaults and meanings come from the Settings model (its fields and defaults) and
the module docstring that documents each variable, so nothing is written twice; a test checks
that every field is listed. Imported only when ``serve --help`` is asked for: it loads the
web stack.
"""

from __future__ import annotations

import argparse
import re
import textwrap
from typing import Any

_BULLET = re.compile(r"^- ``(TENTACLE_[A-Z0-9_]+)`` = (.*)$")


def _documented() -> dict[str, str]:
    """``{VARIABLE: "default: meaning"}`` from the settings module's docstring bullets."""
    from service import settings

    out: dict[str, str] = {}
    current: str | None = None
    for line in (settings.__doc__ or "").splitlines():
        match = _BULLET.match(line.strip())
        if match:
            current = match.group(1)
            out[current] = match.group(2).strip()
        elif current is not None and line.startswith("  ") and line.strip():
            out[current] += " " + line.strip()
        else:
            current = None
    return out


def _default(field: Any) -> str:
    if field.default_factory is not None:
        return "computed"
    return "unset" if field.default is None else str(field.default)


def settings_help() -> str:
    """One entry per ``Settings`` field: the variable, its default and what it sets."""
    from service.settings import Settings

    documented = _documented()
    lines = ["settings (environment variables; the options above override them):"]
    for name, field in Settings.model_fields.items():
        variable = f"TENTACLE_{name.upper()}"
        text = documented.get(variable) or f"``{_default(field)}``"
        text = text.replace("``", "")
        lines += textwrap.wrap(f"{variable} = {text}", width=96, initial_indent="  ",
                               subsequent_indent="      ")
    return "\n".join(lines)


def db_default() -> str:
    from service.settings import Settings

    return str(Settings.model_fields["db_path"].default)


class ServeHelp(argparse.Action):
    """``-h/--help`` of ``serve``: fills in the settings and defaults, then prints the help."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser: argparse.ArgumentParser, _namespace: argparse.Namespace,
                 _values: Any, _option_string: str | None = None) -> None:
        for action in parser._actions:
            if action.dest == "db":
                action.help = (f"SQLite file of stored designs (default: $TENTACLE_DB_PATH, "
                               f"else ./{db_default()})")
        parser.epilog = settings_help()
        if parser.description:  # the raw formatter (kept for the epilog) does not wrap it
            parser.description = textwrap.fill(" ".join(parser.description.split()), width=80)
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        parser.print_help()
        parser.exit()
