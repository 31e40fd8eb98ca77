"""The ``tentacle`` command line (``tentacle_cli.main:main``): serve, design, simulate, scenarios.

An entry point: it may import ``service`` and ``solvers`` (for ``--local`` and ``serve``),
lazily, and nothing imports it.
"""

from .main import build_parser, main

__all__ = ["build_parser", "main"]
