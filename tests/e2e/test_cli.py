"""The ``tentacle`` command as a user runs it: the console script in a subprocess, and
``main(argv)`` in-process against the live service."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import httpx
import pytest

from api_schemas import DesignResponse
from tentacle_cli.main import main

TENTACLE = str(Path(sys.executable).with_name("tentacle"))
QUICK = ["--starts", "1", "--max-iterations", "15", "--time-limit", "20"]
REQUEST = {
    "path": {"points_m": [[0.0, 0.0], [0.001, -0.014], [0.003, -0.028], [0.004, -0.042],
                          [0.004, -0.056]]},
    "obstacles": [{"center_m": [0.009, -0.030], "radius_m": 0.002}],
    "solver": {"starts": 1, "max_iterations": 15, "time_limit_s": 20.0},
}
INVALID = {**REQUEST, "obstacles": [{"center_m": [0.0, -0.03], "radius_m": -0.002}]}


def _tentacle(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([TENTACLE, *args], capture_output=True, text=True, timeout=timeout,
                          check=False)


def _write(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def _mm(value_m: float) -> str:
    return f"{value_m * 1e3:.3f}"


def _table_row(stdout: str, label: str) -> list[str]:
    (line,) = [line for line in stdout.splitlines() if line.strip().startswith(label)]
    return line.split("]")[1].split()


def test_design_scenario_a_local_prints_table_i_and_draws_every_step(tmp_path: Path) -> None:
    out, fig = tmp_path / "a.json", tmp_path / "a.svg"
    run = _tentacle("design", "--scenario", "A", "--local", *QUICK, "--out", str(out),
                    "--plot", str(fig))
    assert run.returncode == 0, run.stderr
    result = DesignResponse.model_validate_json(out.read_text())
    assert result.baseline is not None
    # Table I in mm, shape-forming next to tip-driven, with the improvement in %.
    assert re.search(r"shape-forming\s+tip-driven\s+improvement", run.stdout)
    ours, base = result.metrics, result.baseline.metrics
    for label, key in [("tip RMS, x", "tip_rms_x_m"), ("full-shape RMS, x", "shape_rms_x_m"),
                       ("final tip, x", "final_tip_x_m")]:
        a, b = getattr(ours, key), getattr(base, key)
        cells = _table_row(run.stdout, label)
        assert cells[:2] == [_mm(a), _mm(b)]
        if b:
            assert cells[2:] == [f"{100 * (1 - a / b):.0f}", "%"]
    reduction = result.baseline.shape_error_reduction
    assert f"full-shape error {100 * reduction:.0f} % lower" in run.stdout
    assert "designing scenario A in this process" in run.stderr  # the progress indication
    # The figure: both panels draw one shape per step.
    ids = [el.get("id") or "" for el in ET.parse(fig).iter()]
    n = len(result.shapes)
    for k in range(1, n + 1):
        assert ids.count(f"shape-step-{k}") == 2


def test_design_file_against_the_service_writes_json_and_png(
    live_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    request = _write(tmp_path / "request.json", {**REQUEST, "solver": {**REQUEST["solver"],
                                                                      "seed": 11}})
    out, png = tmp_path / "result.json", tmp_path / "fig.png"
    code = main(["design", str(request), "--url", live_server, "--out", str(out),
                 "--plot", str(png), "--no-baseline"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    result = DesignResponse.model_validate_json(out.read_text())
    assert result.baseline is None  # --no-baseline reached the service
    assert f"design {result.id}: {result.status}." in captured.out
    assert _table_row(captured.out, "full-shape RMS, x") == [_mm(result.metrics.shape_rms_x_m)]
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size < 200_000
    assert f"at {live_server}" in captured.err
    with httpx.Client() as http:  # the design was stored by the service
        assert http.get(f"{live_server}/v1/designs/{result.id}").status_code == 200


def test_design_scenario_against_the_service_fetches_it_and_applies_overrides(
    live_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["design", "--scenario", "B", "--url", live_server, *QUICK, "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("scenario B ")
    # --starts 1 replaced the scenario's own setting: the stored request says so (the
    # printed count may include the deterministic relaxation start, solvers/starts.py)
    design_id = out.split()[2].rstrip(":")
    with httpx.Client() as http:
        stored = http.get(f"{live_server}/v1/designs/{design_id}/request").json()
    assert stored["solver"]["starts"] == 1 and stored["solver"]["seed"] == 3
    assert re.search(r"\b[12] start\(s\)", out)
    assert re.search(r"shape-forming\s+tip-driven\s+improvement", out)


def test_simulate_against_the_service_prints_every_step(
    live_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    request = _write(tmp_path / "sim.json", {
        "magnetization": {"mode": "axial"},
        "fields_t": [[0.0, 0.01], [0.005, 0.01], [0.01, 0.0]],
        "obstacles": REQUEST["obstacles"],
    })
    out = tmp_path / "sim-result.json"
    assert main(["simulate", str(request), "--url", live_server, "--out", str(out), "-q"]) == 0
    lines = capsys.readouterr().out.splitlines()
    steps = [line.split()[0] for line in lines if re.match(r"\s+\d+\s", line)]
    assert steps == ["1", "2", "3"]
    assert len(json.loads(out.read_text())["shapes"]) == 3


def test_scenarios_list_the_same_names_locally_and_from_the_service(
    live_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["scenarios", "--url", live_server, "--json"]) == 0
    remote = [s["name"] for s in json.loads(capsys.readouterr().out)]
    assert main(["scenarios", "--local", "--json"]) == 0
    local = [s["name"] for s in json.loads(capsys.readouterr().out)]
    assert "A" in remote and remote == local


@pytest.mark.parametrize("where", ["remote", "local"])
def test_invalid_request_exits_1_with_the_field_and_the_same_text_either_way(
    where: str, live_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    request = _write(tmp_path / "bad.json", INVALID)
    args = ["--local"] if where == "local" else ["--url", live_server]
    assert main(["design", str(request), *args, "-q"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("tentacle: error: 422 Invalid request")
    assert "obstacles.0.radius_m: Input should be greater than 0" in err


def test_unknown_scenario_exits_1(live_server: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--scenario", "Z9", "--url", live_server, "-q"]) == 1
    assert "404" in capsys.readouterr().err
    assert main(["design", "--scenario", "Z9", "--local", "-q"]) == 1
    assert "no scenario named 'Z9'" in capsys.readouterr().err


def test_unusable_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", str(tmp_path / "missing.json"), "--local"]) == 2
    assert "cannot read" in capsys.readouterr().err
    (tmp_path / "broken.json").write_text("{not json")
    assert main(["design", str(tmp_path / "broken.json"), "--local"]) == 2
    assert "is not JSON" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:  # argparse: a file or --scenario is required
        main(["design"])
    assert info.value.code == 2


def test_unreachable_service_exits_3_with_a_hint(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert main(["scenarios", "--url", f"http://127.0.0.1:{port}"]) == 3
    err = capsys.readouterr().err
    assert "could not reach the design service" in err and "tentacle serve" in err


def test_serve_starts_the_service_with_the_given_port_and_database(tmp_path: Path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    db, log = tmp_path / "served.sqlite3", tmp_path / "serve.log"
    with log.open("w") as log_file:
        proc = subprocess.Popen(
            [TENTACLE, "serve", "--port", str(port), "--db", str(db), "--workers", "1"],
            stdout=log_file, stderr=subprocess.STDOUT,
            env={**os.environ, "TENTACLE_HOST": "127.0.0.1"},
        )
    try:
        deadline = time.monotonic() + 120
        ready = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                answer = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2.0)
                if answer.status_code == 200:  # 503 while the workers warm up
                    ready = answer.json()
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert ready is not None, log.read_text()
        assert ready["workers"] == 1  # --workers reached the service's settings
        assert db.exists()  # --db too
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0


def test_ctrl_c_stops_the_service_and_its_workers_cleanly(tmp_path: Path) -> None:
    """Ctrl-C in a terminal signals the whole process group, workers included: the service
    stops them itself, so no worker prints a KeyboardInterrupt traceback and nothing is left
    behind (no leaked semaphores, no worker processes)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = tmp_path / "serve.log"
    with log.open("w") as log_file:
        proc = subprocess.Popen(
            [TENTACLE, "serve", "--port", str(port), "--db", str(tmp_path / "d.sqlite3"),
             "--workers", "2"],
            stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2.0).status_code == 200:
                    break
            time.sleep(0.2)
        workers = [int(p) for p in subprocess.run(
            ["pgrep", "-g", str(proc.pid)], capture_output=True, text=True, check=False
        ).stdout.split() if int(p) != proc.pid]
        assert workers, log.read_text()  # the pool's processes (and multiprocessing's helper)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = log.read_text()
    assert proc.returncode == 0, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert "leaked" not in text, text
    # the workers and multiprocessing's resource tracker end with the service (a tracker
    # that exited may show as a zombie for a moment, until init reaps it)
    deadline = time.monotonic() + 15
    while alive := [line for line in subprocess.run(
        ["ps", "-o", "stat=,args=", "-g", str(proc.pid)], capture_output=True, text=True,
        check=False,
    ).stdout.splitlines() if not line.lstrip().startswith("Z")]:
        assert time.monotonic() < deadline, alive
        time.sleep(0.2)


def test_precompile_fills_the_cache_that_a_new_process_then_loads(tmp_path: Path) -> None:
    env = {**os.environ, "TENTACLE_CACHE_DIR": str(tmp_path)}
    run = subprocess.run([TENTACLE, "precompile", "--segments", "2", "3"], env=env,
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    entries = sorted((tmp_path / "subproblems").glob("*.npz"))
    # 2 sizes x (no obstacles, the 8 clearance rows a design with obstacles poses)
    # x (with, without field bound) x (planar, 3-D)
    assert len(entries) == 16
    # a worker starting afterwards builds them all from the cache, compiling none
    probe = ("import solvers.subproblem as s\n"
             "s.ParameterMap.compile = None\n"
             "print(s.warm_up())\n")
    loaded = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                            text=True, timeout=300, check=False)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "16"


def test_precompile_refuses_an_impossible_size(tmp_path: Path) -> None:
    env = {**os.environ, "TENTACLE_CACHE_DIR": str(tmp_path)}
    run = subprocess.run([TENTACLE, "precompile", "--segments", "4", "--links-per-segment",
                          "2000"], env=env, capture_output=True, text=True, timeout=60,
                         check=False)
    assert run.returncode == 2
    assert "links" in run.stderr and "Traceback" not in run.stderr


def test_design_writes_the_actuation_figure_and_an_animation_of_every_step(
    tmp_path: Path,
) -> None:
    from PIL import Image

    out, act, gif = tmp_path / "a.json", tmp_path / "act.png", tmp_path / "a.gif"
    run = _tentacle("design", "--scenario", "A", "--local", *QUICK, "--no-baseline",
                    "--out", str(out), "--actuation-plot", str(act), "--animation", str(gif))
    assert run.returncode == 0, run.stderr
    result = DesignResponse.model_validate_json(out.read_text())
    with Image.open(act) as figure:
        assert figure.format == "PNG" and figure.size[0] > 200
    with Image.open(gif) as film:
        assert film.n_frames == len(result.shapes)  # one frame per insertion step
    assert f"animation written to {gif}" in run.stdout
