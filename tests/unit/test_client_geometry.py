"""client.geometry: centreline CSV and STL meshes (binary and ASCII) for 3-D requests, and
`tentacle design --path-csv/--mesh-stl/--lumen-radius-mm` building the request from them."""

from __future__ import annotations

import importlib
import json
import struct
from pathlib import Path

import pytest

from api_schemas import DesignRequest
from client.geometry import (
    GeometryFileError,
    read_centerline_csv,
    read_stl,
    write_stl,
)

# a tetrahedron [m] with outward (counter-clockwise from outside) triangles
TETRA_V = [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]]
TETRA_T = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]


def _facets(vertices: list[list[float]], triangles: list[list[int]]) -> set[tuple]:
    """The mesh as a set of triangles of coordinates (rounded to float32 precision), each
    in a canonical cyclic order: independent of vertex numbering, orientation kept."""
    out = set()
    for tri in triangles:
        corners = [tuple(round(c, 9) for c in vertices[i]) for i in tri]
        k = corners.index(min(corners))
        out.add(tuple(corners[k:] + corners[:k]))
    return out


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "ascii"])
@pytest.mark.parametrize("unit", ["mm", "m"])
def test_stl_round_trip(tmp_path: Path, binary: bool, unit: str) -> None:
    path = tmp_path / "tetra.stl"
    write_stl(path, TETRA_V, TETRA_T, binary=binary, unit=unit)  # type: ignore[arg-type]
    mesh = read_stl(path, unit=unit)  # type: ignore[arg-type]
    assert len(mesh.vertices_m) == 4 and len(mesh.triangles) == 4 and mesh.dropped == 0
    assert _facets(mesh.vertices_m, mesh.triangles) == _facets(TETRA_V, TETRA_T)
    # every edge shared by exactly two triangles, in opposite directions: closed, oriented
    edges = [(t[i], t[(i + 1) % 3]) for t in mesh.triangles for i in range(3)]
    assert sorted(edges) == sorted((b, a) for a, b in edges)


def test_the_unit_of_an_stl_is_the_callers(tmp_path: Path) -> None:
    path = tmp_path / "tetra.stl"
    write_stl(path, TETRA_V, TETRA_T, unit="mm")  # the file holds 10 (mm)
    in_mm = read_stl(path, unit="mm")
    in_m = read_stl(path, unit="m")
    assert max(max(v) for v in in_mm.vertices_m) == pytest.approx(0.01)
    assert max(max(v) for v in in_m.vertices_m) == pytest.approx(10.0)


def test_a_binary_stl_whose_header_says_solid_is_read_as_binary(tmp_path: Path) -> None:
    """Many exporters begin the 80-byte header of a binary file with 'solid'."""
    facets = [[[c * 1e3 for c in TETRA_V[i]] for i in t] for t in TETRA_T]
    data = b"solid exported by a CAD tool".ljust(80, b" ") + struct.pack("<I", len(facets))
    for a, b, c in facets:
        data += struct.pack("<12fH", 0, 0, 0, *a, *b, *c, 0)
    path = tmp_path / "solid.stl"
    path.write_bytes(data)
    mesh = read_stl(path)
    assert _facets(mesh.vertices_m, mesh.triangles) == _facets(TETRA_V, TETRA_T)


def test_degenerate_facets_are_dropped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "mesh.stl"
    write_stl(path, [*TETRA_V, [0.0, 0.0, 0.0]], [*TETRA_T, [0, 4, 1]], binary=False)
    mesh = read_stl(path)  # vertex 4 coincides with vertex 0: a zero-area facet
    assert mesh.dropped == 1 and len(mesh.triangles) == 4
    obstacle = mesh.obstacle()  # what goes on the wire validates
    assert len(obstacle.mesh.triangles) == 4


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "is empty"),
        (b"\xff\xfe not stl at all", "too short for a binary STL"),
        (b"solid x\n facet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n"
         b" endloop\n endfacet\nendsolid x\n", "2 vertices"),
        (b"solid x\n facet normal 0 0 1\n outer loop\n vertex 0 0 zero\n", "3 numbers"),
        (b"solid x\nendsolid x\n", "no triangles"),
        (b"\0" * 80 + struct.pack("<I", 3) + b"\0" * 50, "announces 3 triangles"),
    ],
    ids=["empty", "garbage", "two-vertices", "not-a-number", "no-triangles", "truncated"],
)
def test_bad_stl_files_say_what_is_wrong(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.stl"
    path.write_bytes(content)
    with pytest.raises(GeometryFileError, match=message):
        read_stl(path)


def test_csv_centreline_in_millimetres_or_metres(tmp_path: Path) -> None:
    mm = tmp_path / "mm.csv"
    mm.write_text("x_mm,y_mm,z_mm\n# the insertion point first\n0,0,0\n1.5,-13.8,1\n\n"
                  "4.5,-27.2,3\n")
    m = tmp_path / "m.csv"
    m.write_text("x_m, y_m, z_m\n0,0,0\n0.0015,-0.0138,0.001\n0.0045,-0.0272,0.003\n")
    a, b = read_centerline_csv(mm), read_centerline_csv(m)
    assert len(a) == 3
    for p, q in zip(a, b, strict=True):
        assert p == pytest.approx(q, abs=1e-15)
    request = DesignRequest.model_validate_json(json.dumps({"path": {"points_m": a}}))
    assert request.dimension == 3


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("x,y,z\n0,0,0\n0,-1,0\n", "must state the unit"),
        ("x_mm,y_m,z_mm\n0,0,0\n0,-1,0\n", "must state the unit"),
        ("x_mm,y_mm,z_mm\n0,0,0\n0,-10\n", "line 3: 2 values"),
        ("x_mm,y_mm,z_mm\n0,0,0\n0,-ten,0\n", "line 3: y_mm = '-ten' is not a number"),
        ("x_mm,y_mm,z_mm\n0,0,0\n0,nan,0\n", "not finite"),
        ("x_mm,y_mm,z_mm\n0,0,0\n", "at least 2 points"),
        ("", "empty"),
    ],
    ids=["no-unit", "mixed-units", "short-row", "not-a-number", "nan", "one-point", "empty"],
)
def test_bad_csv_files_say_what_is_wrong(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(GeometryFileError, match=message):
        read_centerline_csv(path)


# ---------------------------------------------------------------------------- CLI
def _design_args(tmp_path: Path, *extra: str) -> list[str]:
    csv = tmp_path / "centreline.csv"
    points = [(0.0, 0.0, 0.0), (1.5, -13.8, 1.0), (4.5, -27.2, 3.0)]
    csv.write_text("x_mm,y_mm,z_mm\n" + "".join(f"{x},{y},{z}\n" for x, y, z in points))
    return ["design", "--local", "-q", "--path-csv", str(csv), *extra]


def test_cli_builds_the_3d_request_from_the_files(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """What --path-csv, --lumen-radius-mm and --mesh-stl put into the request."""
    from tentacle_cli import _local

    main = importlib.import_module("tentacle_cli.main")

    seen: dict[str, object] = {}

    def fake_design(self: object, body: dict[str, object]) -> object:
        seen["body"] = body
        raise main.CommandError("stop here", 1)

    monkeypatch.setattr(_local.Local, "design", fake_design)
    stl = tmp_path / "box.stl"
    shifted = [[x + 0.01, y - 0.01, z] for x, y, z in TETRA_V]
    write_stl(stl, shifted, TETRA_T, binary=True)
    code = main.main(_design_args(tmp_path, "--lumen-radius-mm", "4", "--mesh-stl", str(stl),
                                  "--n-segments", "2"))
    assert code == 1
    body = seen["body"]
    request = DesignRequest.model_validate_json(json.dumps(body))
    assert request.dimension == 3 and request.tentacle.n_segments == 2
    lumen, mesh = request.obstacles
    assert lumen.lumen.radius_m == pytest.approx(0.004)  # type: ignore[union-attr]
    assert lumen.lumen.centerline_m == request.path.points_m  # type: ignore[union-attr]
    got = mesh.mesh  # type: ignore[union-attr]
    assert _facets(got.vertices_m, got.triangles) == _facets(shifted, TETRA_T)


def test_cli_bad_centreline_is_a_usage_error(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    main = importlib.import_module("tentacle_cli.main")
    csv = tmp_path / "c.csv"
    csv.write_text("x,y,z\n0,0,0\n0,-1,0\n")
    assert main.main(["design", "--local", "-q", "--path-csv", str(csv)]) == 2
    assert "must state the unit" in capsys.readouterr().err
    assert main.main(["design", "--local", "-q", "--scenario", "A",
                      "--lumen-radius-mm", "3"]) == 2
    assert "--path-csv" in capsys.readouterr().err


def test_cli_designs_in_3d_at_small_n(tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Smoke: a 2-segment 3-D design in a lumen from the command line, to a result file."""
    main = importlib.import_module("tentacle_cli.main")
    out = tmp_path / "result.json"
    code = main.main(_design_args(tmp_path, "--lumen-radius-mm", "4", "--n-segments", "2",
                                  "--starts", "1", "--max-iterations", "20", "--no-baseline",
                                  "--out", str(out)))
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "3-D" in printed.out and ", x [mm]" not in printed.out
    result = json.loads(out.read_text())
    assert len(result["shapes"][-1]["points_m"][0]) == 3 and "frames" in result["shapes"][-1]
    assert all(len(m["vector_a_m2"]) == 3 for m in result["magnetization"])
    assert result["metrics"]["shape_rms_x_m"] is None


def test_cli_lists_the_builtin_actuators(capsys: pytest.CaptureFixture[str]) -> None:
    from api_schemas import ActuatorSummary

    main = importlib.import_module("tentacle_cli.main")
    assert main.main(["actuators", "--local", "--json"]) == 0
    listed = [ActuatorSummary.model_validate(a) for a in json.loads(capsys.readouterr().out)]
    assert {a.source.kind for a in listed} >= {"coils", "permanent_magnets"}
    assert main.main(["actuators", "--local"]) == 0
    table = capsys.readouterr().out
    assert all(a.name in table for a in listed)
