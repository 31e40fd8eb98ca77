"""The clients' submit()/wait() and sweeps, and ``tentacle sweep``, against the live service."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import pytest

from api_schemas import DesignResponse
from client import AsyncDesignClient, DesignClient, JobCancelledError
from tentacle_cli.main import main

PATH = [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042], [0.004, -0.056]]


def tiny(seed: int) -> dict[str, Any]:
    return {"path": {"points_m": PATH}, "tentacle": {"n_segments": 2},
            "solver": {"starts": 1, "max_iterations": 10, "seed": seed},
            "compare_baseline": False}


def test_submit_then_wait_returns_the_design_with_progress(live_server: str) -> None:
    seen: list[float] = []
    with DesignClient(live_server) as api:
        accepted = api.submit(tiny(101))
        assert accepted.href == f"/v1/jobs/{accepted.id}"
        result = api.wait(accepted, progress=seen.append, timeout_s=120)
        assert isinstance(result, DesignResponse)
        assert api.get_job(accepted.id).design_href == f"/v1/designs/{result.id}"
    assert seen and seen == sorted(seen) and seen[-1] == 1.0


async def test_the_async_client_waits_the_same_way(live_server: str) -> None:
    seen: list[float] = []
    async with AsyncDesignClient(live_server) as api:
        accepted = await api.submit(tiny(102))
        result = await api.wait(accepted.id, progress=seen.append, timeout_s=120)
        assert (await api.get_design(result.id)).id == result.id
    assert seen[-1] == 1.0


def test_waiting_for_a_cancelled_job_raises(live_server: str) -> None:
    radius = 0.15  # a gravity-loaded arc with many starts: runs into its time limit
    arc = [[radius - radius * math.cos(s / radius), -radius * math.sin(s / radius)]
           for s in (0.002 * i for i in range(51))]
    body = {**tiny(103), "path": {"points_m": arc}, "tentacle": {"n_segments": 6},
            "solver": {"starts": 64, "max_iterations": 10_000, "time_limit_s": 50.0}}
    with DesignClient(live_server) as api:
        accepted = api.submit(body)
        assert api.cancel_job(accepted.id).state == "cancelled"
        with pytest.raises(JobCancelledError) as caught:
            api.wait(accepted, timeout_s=30)
        assert caught.value.href == accepted.href


def test_sweep_command_writes_the_table_and_the_figure(live_server: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    grid = {"base": tiny(104), "grid": {"tentacle.n_segments": [2, 3],
                                        "actuation.max_field_t": [0.01, 0.02]}}
    (tmp_path / "grid.json").write_text(json.dumps(grid))
    out, fig = tmp_path / "sweep.csv", tmp_path / "sweep.png"
    code = main(["sweep", str(tmp_path / "grid.json"), "--url", live_server, "--out", str(out),
                 "--plot", str(fig), "-q"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "best admissible" in printed or "no admissible design" in printed
    with out.open(newline="") as table:
        rows = list(csv.DictReader(table))
    assert [(r["tentacle.n_segments"], r["actuation.max_field_t"]) for r in rows] == [
        ("2", "0.01"), ("2", "0.02"), ("3", "0.01"), ("3", "0.02")]
    assert all(r["state"] == "succeeded" and float(r["shape_rms_m"]) >= 0 for r in rows)
    assert {r["admissible"] for r in rows} <= {"true", "false"}
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
