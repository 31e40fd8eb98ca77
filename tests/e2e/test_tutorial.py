"""docs/tutorial.md as a user runs it: every bash block, in order, in an empty directory,
against the live service (the install and `tentacle serve` blocks are what the fixtures
already did). The outputs the tutorial quotes must be what the commands print."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[2]
TUTORIAL = ROOT / "docs" / "tutorial.md"
DOCUMENTED_URL = "http://127.0.0.1:8000"


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", TUTORIAL.read_text(encoding="utf-8"), re.S)


def test_every_command_of_the_tutorial_works_and_prints_what_it_quotes(
    live_server: str, tmp_path: Path
) -> None:
    setup = [b for b in _blocks("bash") if "pip install" in b or "tentacle serve" in b]
    assert len(setup) == 2  # the install and the server: provided by the test session
    script = "\n".join(["set -euo pipefail"] + [
        b.replace(DOCUMENTED_URL, live_server) for b in _blocks("bash") if b not in setup])
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("TENTACLE_URL", None)
    # the commands import this checkout, the code the service fixture runs: after a
    # non-editable install (CI's `pip install .`) the installed copy is the same code with
    # numba's cache of its own, still cold here, and the 3-D design compiled every 3-D kernel
    # a second time (about 70 s of CPU). The installed copy is tested by tests/e2e/test_cli.py
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])
    run = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    # what the tutorial shows of the output, verbatim
    for quoted in _blocks("text"):
        for line in quoted.strip().splitlines():
            assert line.strip() in run.stdout, line
    for output in ("request.json", "design.json", "design-with-history.json",
                   "stored-request.json", "result.json", "result-local.json", "figure.png",
                   "design.png", "centreline.csv", "lumen.stl", "design3d.json",
                   "design3d.png"):
        assert (tmp_path / output).stat().st_size > 0, output
    assert "\n201\n" in run.stdout
    assert re.search(r"^\d+ iterations logged$", run.stdout, re.M)
