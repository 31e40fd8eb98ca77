"""The ``tentacle`` command line: serve the design service, design, simulate, list scenarios.

Exit codes: 0 success (a design that did not converge is still a result: read its status),
1 the service or the solver rejected the problem or failed (the problem's detail is
printed), 2 unusable input (bad arguments, unreadable or invalid JSON file), 3 the service
could not be reached or timed out.

Everything on the wire and in files is SI; the printed tables show mm and mT.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import httpx
from pydantic import ValidationError

import client
from api_schemas import DesignExport, DesignResponse, SimulationResponse, Sweep

from ._errors import EXIT_FAILED, EXIT_OK, EXIT_UNREACHABLE, EXIT_USAGE, CommandError
from ._progress import Progress, ProgressBar
from ._serve_help import ServeHelp
from ._tables import actuators_table, design_table, scenarios_table, simulation_table

DEFAULT_URL = "http://127.0.0.1:8000"

# ------------------------------------------------------------------------- parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _version() -> str:
    try:
        return metadata.version("magnetic-tentacle-design")
    except metadata.PackageNotFoundError:  # run from a tree that was never installed
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tentacle",
        description="Design magnetisation and field sequences for magnetic soft continuum "
        "robots (SI units in files and on the wire; tables in mm and mT).",
    )
    parser.add_argument("--version", action="version",
                        version=f"tentacle {_version()} (magnetic-tentacle-design)")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = commands.add_parser(
        "serve", help="run the design service (HTTP, JSON)", add_help=False,
        description="Serve the design API (POST /v1/designs, exports, jobs, sweeps) and the "
        "browser viewer at /viewer until interrupted. The options override the TENTACLE_* "
        "environment variables listed below.",
    )
    serve.add_argument("-h", "--help", action=ServeHelp,
                       help="show this help, with every setting, and exit")
    serve.add_argument("--host", default=None,
                       help="interface to bind (default: $TENTACLE_HOST, else 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None,
                       help="TCP port (default: $TENTACLE_PORT, else 8000)")
    serve.add_argument("--db", type=Path, default=None, metavar="PATH",
                       help="SQLite file of stored designs (default: $TENTACLE_DB_PATH)")
    serve.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                       help="solver processes (default: $TENTACLE_WORKERS, else the CPU count)")

    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--url", default=os.environ.get("TENTACLE_URL", DEFAULT_URL),
                       help=f"the service (default $TENTACLE_URL or {DEFAULT_URL})")
    where.add_argument("--local", action="store_true",
                       help="run in this process instead of asking a service")
    where.add_argument("--timeout", type=_positive_float, default=None, metavar="S",
                       help="seconds to wait for the service's answer (default 120)")
    where.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")

    outputs = argparse.ArgumentParser(add_help=False)
    outputs.add_argument("--out", type=Path, metavar="FILE.json", help="write the result JSON")
    outputs.add_argument("--plot", type=Path, metavar="FIG.png|FIG.svg",
                         help="draw the insertion (needs matplotlib: the [plot] extra)")
    outputs.add_argument("--actuation-plot", type=Path, metavar="FIG.png|FIG.svg",
                         help="draw the field per step and the magnetisation per segment")
    outputs.add_argument("--animation", type=Path, metavar="FILM.gif",
                         help="write the insertion as an animated GIF, one frame per step")

    design = commands.add_parser(
        "design", parents=[where, outputs], help="design magnetisation and fields for a path",
        description="Solve a design problem (a DesignRequest JSON file, or a built-in "
        "scenario) and print its Table I errors next to the tip-driven baseline.",
    )
    source = design.add_mutually_exclusive_group(required=True)
    source.add_argument("file", nargs="?", type=Path, metavar="FILE.json",
                        help="the request (docs/wire-format.md); '-' reads stdin")
    source.add_argument("--scenario", metavar="NAME", help="a built-in scenario (A, B, ...)")
    source.add_argument("--path-csv", type=Path, metavar="PATH.csv",
                        help="design for this centreline (header x_mm,y_mm,z_mm or x_m,y_m,z_m: "
                        "a 3-D path; first point = insertion point), default tentacle")
    anatomy = design.add_argument_group("3-D anatomy (added to the request's obstacles)")
    anatomy.add_argument("--mesh-stl", type=Path, metavar="ANATOMY.stl",
                         help="a surface mesh the tentacle must not cross (binary or ASCII STL)")
    anatomy.add_argument("--stl-unit", choices=("mm", "m"), default="mm",
                         help="length unit of the STL file (STL stores none; default mm, "
                         "what segmentation tools export)")
    anatomy.add_argument("--lumen-radius-mm", type=_positive_float, metavar="R",
                         help="with --path-csv: a lumen of this radius [mm] around the "
                         "centreline, which the tentacle must stay inside")
    anatomy.add_argument("--n-segments", type=_positive_int, metavar="N",
                         help="tentacle.n_segments (default: as many as the path needs)")
    tuning = design.add_argument_group("solver overrides (merged into the request)")
    tuning.add_argument("--starts", type=_positive_int, help="number of starts")
    tuning.add_argument("--seed", type=int, help="seed of the starts")
    tuning.add_argument("--max-iterations", type=_positive_int,
                        help="design iterations per start (solver.max_iterations)")
    tuning.add_argument("--time-limit", type=_positive_float, metavar="S",
                        help="wall-clock budget of the design [s]")
    tuning.add_argument("--no-baseline", action="store_true",
                        help="skip the tip-driven comparison")
    tuning.add_argument("--history", action="store_true",
                        help="include the per-iteration log (diagnostics.history) in --out")
    tuning.add_argument("--robust", action="store_true",
                        help="also report the spread over sampled tentacles (the request's "
                        "robustness block, or the default tolerances: remanence +-10 %%, "
                        "Young's modulus +-20 %%, magnetisation +-5 deg, 64 samples)")
    tuning.add_argument("--robust-design", action="store_true",
                        help="robust design: re-optimise the design for sampled tentacles and "
                        "keep it when the report prefers it (robustness.optimize; implies "
                        "--robust)")

    simulate = commands.add_parser(
        "simulate", parents=[where, outputs], help="predict the insertion for given inputs",
        description="Forward simulation of a SimulationRequest JSON file: the shape, "
        "stability and clearance at every step.",
    )
    simulate.add_argument("file", type=Path, metavar="FILE.json",
                          help="the request; '-' reads stdin")

    sweep = commands.add_parser(
        "sweep", parents=[where], help="design many tentacles over a parameter grid",
        description="Run a sweep (a SweepRequest JSON file: base request, grid of dotted "
        "parameter paths, optional paths) on the service and rank its designs by error and "
        "admissibility.",
    )
    sweep.add_argument("file", type=Path, metavar="GRID.json", help="the sweep; '-' reads stdin")
    sweep.add_argument("--out", type=Path, metavar="FILE.csv",
                       help="write the table (parameters, shape_rms_m, admissible) as CSV")
    sweep.add_argument("--plot", type=Path, metavar="FIG.png|FIG.svg",
                       help="draw the errors, best tentacle marked (needs matplotlib)")

    export = commands.add_parser(
        "export", parents=[where],
        help="a design as a fabrication and actuation sheet (CSV or JSON)",
        description="Write a design's magnetisation per segment (A m^2, angle from the "
        "segment's axis in degrees) and field per step (mT, angle from +x in degrees) as CSV "
        "or JSON (docs/export.md). The design is a stored design's id (asked of the service) "
        "or a result JSON file written by `tentacle design --out`.",
    )
    export.add_argument("design", metavar="ID|FILE.json",
                        help="a stored design's id, or a result JSON file ('-' reads stdin)")
    export.add_argument("--format", choices=("csv", "json"), default="csv",
                        help="csv (default) or json")
    export.add_argument("--table", choices=("segments", "steps"), default=None,
                        help="CSV: only this table (default: both, separated by an empty line)")
    export.add_argument("--out", type=Path, metavar="FILE",
                        help="write the sheet to FILE (default: print it)")

    scenarios = commands.add_parser(
        "scenarios", parents=[where], help="list the built-in scenarios",
        description="List the built-in design problems (name, segments, obstacles, title); "
        "`tentacle design --scenario NAME` solves one.",
    )
    scenarios.add_argument("--json", action="store_true", help="print JSON instead of a table")

    actuators = commands.add_parser(
        "actuators", parents=[where], help="list the built-in actuators",
        description="List the built-in coil systems and magnet arrangements (name, kind, "
        "geometry); put one into a request as \"actuation\": {\"source\": {\"kind\": "
        "\"builtin\", \"name\": NAME}}.",
    )
    actuators.add_argument("--json", action="store_true",
                           help="print JSON (each with its full source) instead of a table")

    precompile = commands.add_parser(
        "precompile", help="compile the convex subproblems of some sizes, once per machine",
        description="Compile the design's convex subproblems for these tentacle sizes into "
        "the on-disk cache ($TENTACLE_CACHE_DIR, else ~/.cache/tentacle), so that no design "
        "of these sizes compiles inside a request (seconds at 32 segments). Service workers "
        "load what is cached when they start.",
    )
    precompile.add_argument("--segments", type=_positive_int, nargs="+", default=[4, 6, 8],
                            metavar="N", help="numbers of segments (default: 4 6 8)")
    precompile.add_argument("--links-per-segment", type=_positive_int, default=2, metavar="L",
                            help="model resolution (default 2, the service's default)")
    precompile.add_argument("--stability-rank", type=_positive_int, default=2, metavar="R",
                            help="softest modes in the stability constraint (default 2)")
    precompile.add_argument("--backend", choices=["clarabel", "osqp", "all"],
                            default="clarabel",
                            help="the solver.backend the designs will use (default clarabel)")
    precompile.add_argument("--dim", choices=["2", "3", "both"], default="both",
                            help="planar (2) or 3-D (3) requests, or both (default)")
    return parser


# ------------------------------------------------------------------------ backends


class Remote:
    """Ask a running service through :class:`client.DesignClient`."""

    def __init__(self, url: str, timeout_s: float | None) -> None:
        timeout = (client.DEFAULT_TIMEOUT if timeout_s is None
                   else httpx.Timeout(timeout_s, connect=client.DEFAULT_TIMEOUT.connect))
        self.api = client.DesignClient(url, timeout=timeout)
        self.where = url
        self.timeout_s = timeout_s  # bounds a whole wait for a job, too

    def design(self, body: dict[str, Any], bar: ProgressBar | None = None) -> DesignResponse:
        # a job, so a long solve outlives no HTTP timeout and its progress can be shown
        job = self.api.submit(body)
        # the iteration log is a display option: the job's design has it only when fetched so
        history = bool((body.get("solver") or {}).get("history"))
        return self.api.wait(job, progress=bar.update if bar is not None else None,
                             timeout_s=self.timeout_s, include_history=history)

    def sweep(self, body: dict[str, Any], bar: ProgressBar) -> Sweep:
        accepted = self.api.sweep(body)
        return self.api.wait_sweep(
            accepted, on_update=lambda s: bar.update(s.progress, f"{s.done}/{s.total} items"),
            timeout_s=self.timeout_s,
        )

    def simulate(self, body: dict[str, Any]) -> SimulationResponse:
        return self.api.simulate(body)

    def scenarios(self) -> list[Any]:
        return self.api.scenarios()

    def scenario(self, name: str) -> dict[str, Any]:
        return self.api.scenario(name).model_dump(mode="json")

    def actuators(self) -> list[Any]:
        return self.api.actuators()

    def close(self) -> None:
        self.api.close()


def _backend(args: argparse.Namespace) -> Any:
    if args.local:
        from ._local import Local  # imports the numerical core: only when asked

        return Local()
    return Remote(args.url, args.timeout)


# ------------------------------------------------------------------------ commands


def _read_json(path: Path) -> dict[str, Any]:
    try:
        text = sys.stdin.read() if str(path) == "-" else path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CommandError(f"cannot read {path}: {exc.strerror or exc}", EXIT_USAGE) from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CommandError(f"{path} is not JSON: {exc}", EXIT_USAGE) from exc
    if not isinstance(data, dict):
        raise CommandError(f"{path} must hold a JSON object, not {type(data).__name__}",
                           EXIT_USAGE)
    return data


def _apply_overrides(body: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    solver = dict(body.get("solver") or {})
    for option, key in (("starts", "starts"), ("seed", "seed"),
                        ("max_iterations", "max_iterations"), ("time_limit", "time_limit_s")):
        value = getattr(args, option)
        if value is not None:
            solver[key] = value
    if args.history:
        solver["history"] = True
    body = {**body, "solver": solver} if solver else dict(body)
    if args.no_baseline:
        body["compare_baseline"] = False
    if (args.robust or args.robust_design) and body.get("robustness") is None:
        body["robustness"] = {}  # the contract's default tolerances
    if args.robust_design:
        body["robustness"] = {**body["robustness"], "optimize": True}
    return body


def _actuators_for_plot(backend: Any, args: argparse.Namespace,
                        body: dict[str, Any]) -> list[Any] | None:
    """The built-in actuators, when the actuation figure needs a named one's bounds."""
    source = (body.get("actuation") or {}).get("source") or {}
    if getattr(args, "actuation_plot", None) is None or source.get("kind") != "builtin":
        return None
    return backend.actuators()


def _write_outputs(result: Any, args: argparse.Namespace, request: dict[str, Any],
                   actuators: list[Any] | None = None) -> None:
    if args.out is not None:
        args.out.write_text(result.model_dump_json(indent=2) + "\n", encoding="utf-8")
        print(f"result written to {args.out}")
    if args.plot is not None:
        from client import plot

        title = f"Scenario {args.scenario}" if getattr(args, "scenario", None) else None
        try:
            plot.insertion(result, args.plot, request=request, title=title)
        except ValueError as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
        print(f"figure written to {args.plot}")
    if getattr(args, "actuation_plot", None) is not None:
        from client import plot

        try:
            plot.actuation(result, args.actuation_plot, request=request, actuators=actuators)
        except ValueError as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
        print(f"figure written to {args.actuation_plot}")
    if getattr(args, "animation", None) is not None:
        from client import plot

        try:
            plot.animation(result, args.animation, request=request)
        except ValueError as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
        print(f"animation written to {args.animation}")


def _apply_anatomy(body: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """The request with the centreline (--path-csv), mesh (--mesh-stl) and lumen
    (--lumen-radius-mm) of the command line; a file that cannot be read is a usage error."""
    from client import geometry  # standard library only

    body = dict(body)
    try:
        obstacles = list(body.get("obstacles") or [])
        if args.path_csv is not None:
            points = geometry.read_centerline_csv(args.path_csv)
            body["path"] = {"points_m": points}
            if args.lumen_radius_mm is not None:
                lumen = geometry.lumen_obstacle(points, args.lumen_radius_mm * 1e-3)
                obstacles.append(lumen.model_dump(mode="json"))
        elif args.lumen_radius_mm is not None:
            raise CommandError("--lumen-radius-mm needs the centreline: give --path-csv",
                               EXIT_USAGE)
        if args.mesh_stl is not None:
            mesh = geometry.read_stl(args.mesh_stl, unit=args.stl_unit)
            if mesh.dropped:
                print(f"{args.mesh_stl}: {mesh.dropped} degenerate triangle(s) left out",
                      file=sys.stderr)
            obstacles.append(mesh.obstacle().model_dump(mode="json"))
    except (geometry.GeometryFileError, ValidationError) as exc:
        raise CommandError(str(exc), EXIT_USAGE) from exc
    if obstacles:
        body["obstacles"] = obstacles
    if args.n_segments is not None:
        body["tentacle"] = {**(body.get("tentacle") or {}), "n_segments": args.n_segments}
    return body


def cmd_design(args: argparse.Namespace) -> int:
    backend = _backend(args)
    try:
        if args.scenario is not None:
            body = backend.scenario(args.scenario)
            what = f"designing scenario {args.scenario}"
        elif args.path_csv is not None:
            body = {}
            what = f"designing for {args.path_csv}"
        else:
            body = _read_json(args.file)
            what = f"designing {args.file}"
        body = _apply_overrides(_apply_anatomy(body, args), args)
        if args.local:
            with Progress(f"{what} in this process", enabled=not args.quiet):
                result = backend.design(body)
        else:
            with ProgressBar(f"{what} at {backend.where}", enabled=not args.quiet) as bar:
                result = backend.design(body, bar)
        actuators = _actuators_for_plot(backend, args, body)
    finally:
        backend.close()
    print(design_table(result, args.scenario))
    _write_outputs(result, args, body, actuators)
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace) -> int:
    backend = _backend(args)
    try:
        body = _read_json(args.file)
        with Progress(f"simulating {args.file}", enabled=not args.quiet):
            result = backend.simulate(body)
        actuators = _actuators_for_plot(backend, args, body)
    finally:
        backend.close()
    print(simulation_table(result))
    _write_outputs(result, args, body, actuators)
    return EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from ._sweep import plot_sweep, sweep_table, write_csv

    if args.local:
        raise CommandError("sweep runs on a service (tentacle serve); --local is not "
                           "supported", EXIT_USAGE)
    body = _read_json(args.file)
    backend = Remote(args.url, args.timeout)
    try:
        with ProgressBar(f"sweeping {args.file} at {backend.where}",
                         enabled=not args.quiet) as bar:
            result = backend.sweep(body, bar)
    finally:
        backend.close()
    print(sweep_table(result))
    if args.out is not None:
        write_csv(result, args.out)
        print(f"table written to {args.out}")
    if args.plot is not None:
        try:
            plot_sweep(result, args.plot)
        except ValueError as exc:
            raise CommandError(str(exc), EXIT_FAILED) from exc
        print(f"figure written to {args.plot}")
    return EXIT_OK


def _is_result_file(text: str) -> bool:
    return text == "-" or text.endswith(".json") or Path(text).is_file()


def _design_of(args: argparse.Namespace) -> DesignResponse:
    if _is_result_file(args.design):
        data = _read_json(Path(args.design))
        try:
            return DesignResponse.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "(top level)"
            raise CommandError(f"{args.design} is not a design result ({exc.error_count()} "
                               f"error(s), first at {where}: {first['msg']}); write one with "
                               "`tentacle design --out FILE.json`", EXIT_USAGE) from exc
    if args.local:
        raise CommandError("--local exports a result file (tentacle design --local --out "
                           "FILE.json), not a stored design's id", EXIT_USAGE)
    backend = Remote(args.url, args.timeout)
    try:
        return backend.api.get_design(args.design)
    finally:
        backend.close()


def cmd_export(args: argparse.Namespace) -> int:
    if args.table is not None and args.format != "csv":
        raise CommandError("--table applies to --format csv only", EXIT_USAGE)
    # the sheet is made here from the design, by the same function as the service's export
    sheet = DesignExport.from_design(_design_of(args))
    text = sheet.to_csv(args.table) if args.format == "csv" else sheet.to_json()
    if args.out is None:
        sys.stdout.write(text.replace("\r\n", "\n"))
    else:
        args.out.write_text(text, encoding="utf-8", newline="")
        print(f"{args.format.upper()} sheet of design {sheet.design_id} written to {args.out}")
    return EXIT_OK


def cmd_scenarios(args: argparse.Namespace) -> int:
    backend = _backend(args)
    try:
        items = backend.scenarios()
    finally:
        backend.close()
    if args.json:
        print(json.dumps([s.model_dump(mode="json") for s in items], indent=2))
    else:
        print(scenarios_table(items))
    return EXIT_OK


def cmd_actuators(args: argparse.Namespace) -> int:
    backend = _backend(args)
    try:
        items = backend.actuators()
    finally:
        backend.close()
    if args.json:
        print(json.dumps([a.model_dump(mode="json") for a in items], indent=2))
    else:
        print(actuators_table(items))
    return EXIT_OK


def cmd_serve(args: argparse.Namespace) -> int:
    from service import run  # the service's own entry point: settings, pool, uvicorn

    # Options left out (None) fall back to TENTACLE_* variables and the Settings defaults.
    run(host=args.host, port=args.port, db=args.db, workers=args.workers)
    return EXIT_OK


def cmd_precompile(args: argparse.Namespace) -> int:
    import time

    from solvers import subproblem

    where = subproblem.cache_dir()
    if where is None:
        raise CommandError("the subproblem cache is off (TENTACLE_CACHE_DIR=off)", EXIT_FAILED)
    backends = tuple(subproblem.Backend) if args.backend == "all" else (
        subproblem.Backend(args.backend),)
    dims = (2, 3) if args.dim == "both" else (int(args.dim),)
    for n in args.segments:
        t0 = time.perf_counter()
        try:
            # what a design of this size poses, with and without obstacles
            keys = [key for dim in dims
                    for key in subproblem.precompile(n, args.links_per_segment,
                                                     args.stability_rank, backends, dim)]
        except ValueError as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
        print(f"{n:3d} segments: {len(keys)} subproblems in {time.perf_counter() - t0:.1f} s")
    print(f"cached in {where}")
    return EXIT_OK


COMMANDS = {"serve": cmd_serve, "design": cmd_design, "simulate": cmd_simulate,
            "sweep": cmd_sweep, "export": cmd_export, "scenarios": cmd_scenarios,
            "actuators": cmd_actuators, "precompile": cmd_precompile}


def _describe(error: client.DesignError) -> tuple[str, int]:
    if isinstance(error, client.WaitTimeoutError):
        return str(error), EXIT_UNREACHABLE
    if isinstance(error, client.APIConnectionError):
        hint = ("" if isinstance(error, client.APITimeoutError) else
                "\nis the service running? start it with `tentacle serve`, or use --local")
        return f"{error}{hint}", EXIT_UNREACHABLE
    return str(error), EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (the console script exits with it)."""
    # before numpy loads (it is imported lazily, by --local and serve): threaded BLAS makes
    # the small dense solves of the design 10-100x slower on a busy 2-core machine
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except CommandError as exc:
        print(f"tentacle: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except client.DesignError as exc:
        message, code = _describe(exc)
        print(f"tentacle: error: {message}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("tentacle: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `tentacle scenarios | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
