"""Anatomy files for 3-D requests: a centreline from CSV, a lumen or anatomy mesh from STL.

Standard library only (the client depends on api_schemas and httpx alone). The STL reader
is our own: the format is two fixed layouts (80-byte header, a count and 50-byte records;
or ``solid``/``facet``/``vertex`` text), so a parser is a few dozen lines, whereas
numpy-stl would bring numpy and its own dependencies into every client install for it.

Everything returned is in metres (the wire's unit). A CSV states its unit in its header;
an STL file has no unit at all, so the caller says which (segmentation tools such as
3D Slicer export millimetres, the default).

>>> from client.geometry import read_centerline_csv, read_stl      # doctest: +SKIP
>>> points = read_centerline_csv("airway.csv")                       # [[x, y, z], ...] [m]
>>> mesh = read_stl("bronchi.stl", unit="mm")
>>> request = {"path": {"points_m": points}, "obstacles": [mesh.obstacle()]}
"""

from __future__ import annotations

import csv
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from api_schemas import LumenObstacle, MeshObstacle, PointsPath

Unit = Literal["mm", "m"]
_SCALE = {"mm": 1e-3, "m": 1.0}  # [m per unit]

__all__ = [
    "GeometryFileError",
    "Mesh",
    "lumen_obstacle",
    "points_path",
    "read_centerline_csv",
    "read_stl",
    "write_stl",
]


class GeometryFileError(ValueError):
    """A centreline or mesh file that cannot be read: says which file, where and why."""


# ------------------------------------------------------------------------- CSV
_HEADERS = {
    ("x_mm", "y_mm", "z_mm"): "mm",
    ("x_m", "y_m", "z_m"): "m",
    ("x_mm", "y_mm"): "mm",
    ("x_m", "y_m"): "m",
}


def read_centerline_csv(path: str | Path) -> list[list[float]]:
    """The points [m] of a centreline CSV, in file order.

    The first row is the header and states the unit: ``x_mm,y_mm,z_mm`` (millimetres) or
    ``x_m,y_m,z_m`` (metres); ``x_mm,y_mm`` / ``x_m,y_m`` give a planar path. Blank lines
    and lines starting with ``#`` are skipped. The points are in the insertion frame: the
    first is the insertion point (the service answers 422 if it is not the origin).

    Raises GeometryFileError for an unreadable file, another header, a row with the wrong
    number of values, or a value that is not a finite number (with the line number).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise GeometryFileError(f"cannot read {path}: {exc}") from exc
    rows = [
        (number, row)
        for number, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise GeometryFileError(f"{path} is empty: a header x_mm,y_mm,z_mm (or x_m,y_m,z_m) "
                                "and one row per point are needed")
    line, header = rows[0]
    names = tuple(c.strip().lower() for c in header)
    unit = _HEADERS.get(names)
    if unit is None:
        raise GeometryFileError(
            f"{path}, line {line}: the header is {','.join(names)!r}; it must state the unit: "
            "x_mm,y_mm,z_mm (millimetres) or x_m,y_m,z_m (metres)"
        )
    scale = _SCALE[unit]
    points: list[list[float]] = []
    for line, row in rows[1:]:
        if len(row) != len(names):
            raise GeometryFileError(
                f"{path}, line {line}: {len(row)} values, but the header names {len(names)}"
            )
        point = []
        for name, cell in zip(names, row, strict=True):
            try:
                value = float(cell)
            except ValueError:
                raise GeometryFileError(
                    f"{path}, line {line}: {name} = {cell.strip()!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise GeometryFileError(f"{path}, line {line}: {name} = {cell.strip()} is not "
                                        "finite")
            point.append(value * scale)
        points.append(point)
    if len(points) < 2:
        raise GeometryFileError(f"{path}: a centreline needs at least 2 points, "
                                f"{len(points)} given")
    return points


# ------------------------------------------------------------------------- STL
@dataclass(frozen=True, slots=True)
class Mesh:
    """An indexed triangle mesh [m]: shared vertices, triangles as 0-based index triples.

    ``dropped`` counts the file's triangles left out because two of their corners coincide
    (a zero-area facet, common in exported meshes; the wire refuses them)."""

    vertices_m: list[list[float]]
    triangles: list[list[int]]
    dropped: int = 0

    def obstacle(self) -> MeshObstacle:
        """The mesh as a request obstacle ``{"mesh": {...}}`` (validated)."""
        return MeshObstacle.model_validate(
            {"mesh": {"vertices_m": self.vertices_m, "triangles": self.triangles}}
        )


def _is_binary(data: bytes) -> bool:
    # A binary STL is 84 + 50 n bytes with n in bytes 80-84; its 80-byte header may begin
    # with "solid" too (many exporters write that), so the size decides, not the first word
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * count:
            return True
    return data.lstrip()[:5].lower() != b"solid"


def _binary_facets(data: bytes, path: Path) -> list[tuple[tuple[float, ...], ...]]:
    if len(data) < 84:
        raise GeometryFileError(f"{path}: {len(data)} bytes is too short for a binary STL")
    (count,) = struct.unpack_from("<I", data, 80)
    if len(data) < 84 + 50 * count:
        raise GeometryFileError(
            f"{path}: the binary STL header announces {count} triangles "
            f"({84 + 50 * count} bytes), but the file has {len(data)} bytes"
        )
    facets = []
    for record in struct.iter_unpack("<12fH", data[84 : 84 + 50 * count]):
        facets.append((record[3:6], record[6:9], record[9:12]))
    return facets


def _ascii_facets(data: bytes, path: Path) -> list[tuple[tuple[float, ...], ...]]:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise GeometryFileError(f"{path}: neither a binary STL (its size does not match its "
                                "triangle count) nor an ASCII one") from None
    facets: list[tuple[tuple[float, ...], ...]] = []
    corners: list[tuple[float, ...]] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        words = raw.split()
        if not words:
            continue
        keyword = words[0].lower()
        if keyword == "vertex":
            try:
                corner = tuple(float(w) for w in words[1:4])
            except ValueError:
                corner = ()
            if len(words) != 4 or len(corner) != 3:
                raise GeometryFileError(f"{path}, line {number}: a vertex needs 3 numbers: "
                                        f"{raw.strip()!r}")
            corners.append(corner)
        elif keyword == "endloop":
            if len(corners) != 3:
                raise GeometryFileError(
                    f"{path}, line {number}: a facet has {len(corners)} vertices, not 3"
                )
            facets.append((corners[0], corners[1], corners[2]))
            corners = []
    if corners:
        raise GeometryFileError(f"{path}: the last facet is not closed (endloop missing)")
    return facets


def read_stl(path: str | Path, *, unit: Unit = "mm") -> Mesh:
    """An STL file (binary or ASCII, told apart by the binary layout's size) as an indexed
    mesh [m]. ``unit`` is the file's length unit (STL stores none): ``"mm"`` (what
    segmentation tools export) or ``"m"``. Corners with identical coordinates become one
    vertex; facets whose corners coincide are dropped (``Mesh.dropped``).

    Raises GeometryFileError for an unreadable, truncated or malformed file, no triangles,
    or a coordinate that is not finite.
    """
    if unit not in _SCALE:
        raise GeometryFileError(f"unit must be 'mm' or 'm', not {unit!r}")
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise GeometryFileError(f"cannot read {path}: {exc.strerror or exc}") from exc
    if not data.strip():
        raise GeometryFileError(f"{path} is empty")
    facets = _binary_facets(data, path) if _is_binary(data) else _ascii_facets(data, path)
    if not facets:
        raise GeometryFileError(f"{path} holds no triangles")
    scale = _SCALE[unit]
    index: dict[tuple[float, ...], int] = {}
    vertices: list[list[float]] = []
    triangles: list[list[int]] = []
    dropped = 0
    for t, facet in enumerate(facets):
        tri = []
        for corner in facet:
            if not all(math.isfinite(c) for c in corner):
                raise GeometryFileError(f"{path}: triangle {t} has a non-finite coordinate")
            i = index.get(corner)
            if i is None:
                i = index[corner] = len(vertices)
                vertices.append([c * scale for c in corner])
            tri.append(i)
        if len(set(tri)) < 3:
            dropped += 1
        else:
            triangles.append(tri)
    if not triangles:
        raise GeometryFileError(f"{path}: every triangle is degenerate")
    return Mesh(vertices_m=vertices, triangles=triangles, dropped=dropped)


def _normal(a: Sequence[float], b: Sequence[float], c: Sequence[float]) -> tuple[float, ...]:
    u = [b[i] - a[i] for i in range(3)]
    v = [c[i] - a[i] for i in range(3)]
    n = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    length = math.sqrt(sum(x * x for x in n))
    return tuple(x / length for x in n) if length > 0 else (0.0, 0.0, 0.0)


def write_stl(
    path: str | Path,
    vertices: Sequence[Sequence[float]],
    triangles: Sequence[Sequence[int]],
    *,
    binary: bool = True,
    unit: Unit = "mm",
    name: str = "tentacle",
) -> None:
    """Write a mesh given in metres as an STL file in ``unit`` (binary or ASCII), with the
    facet normals of the right-hand rule (outward for counter-clockwise triangles)."""
    scale = 1.0 / _SCALE[unit]
    facets = [[[c * scale for c in vertices[i]] for i in tri] for tri in triangles]
    path = Path(path)
    if binary:
        header = f"{name} (binary STL, {unit})".encode("ascii")[:80].ljust(80, b" ")
        parts = [header, struct.pack("<I", len(facets))]
        for a, b, c in facets:
            parts.append(struct.pack("<12fH", *_normal(a, b, c), *a, *b, *c, 0))
        path.write_bytes(b"".join(parts))
        return
    lines = [f"solid {name}"]
    for a, b, c in facets:
        lines.append("  facet normal {:.9e} {:.9e} {:.9e}".format(*_normal(a, b, c)))
        lines.append("    outer loop")
        lines += ["      vertex {:.9e} {:.9e} {:.9e}".format(*p) for p in (a, b, c)]
        lines += ["    endloop", "  endfacet"]
    lines.append(f"endsolid {name}")
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


# ------------------------------------------------------------------ request parts
def points_path(points_m: Sequence[Sequence[float]]) -> PointsPath:
    """A request path ``{"points_m": ...}`` (validated) of points [m]."""
    return PointsPath.model_validate({"points_m": [list(map(float, p)) for p in points_m]})


def lumen_obstacle(
    centerline_m: Sequence[Sequence[float]], radius_m: float | Sequence[float]
) -> LumenObstacle:
    """A lumen around a centreline [m] of one radius or one per point [m] (validated)."""
    radius: float | list[float] = (
        float(radius_m) if isinstance(radius_m, int | float) else [float(r) for r in radius_m]
    )
    return LumenObstacle.model_validate(
        {"lumen": {"centerline_m": [list(map(float, p)) for p in centerline_m],
                   "radius_m": radius}}
    )
