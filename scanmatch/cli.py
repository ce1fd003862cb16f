"""The ``scanmatch`` command: a thin layer over the library.

Every user error ends as one line on stderr and exit code 2; an unexpected
failure ends as one line and exit code 1 (set SCANMATCH_DEBUG=1 for the
traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line with exit code 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(2, f"scanmatch: error: {message} (see `{self.prog} --help`)\n")


def _add_match_options(p: argparse.ArgumentParser) -> None:
    from .matching import MatchOptions

    d = MatchOptions()
    g = p.add_argument_group("matcher options")
    g.add_argument("--k", type=int, default=d.k, help=f"eigenbasis size (default {d.k})")
    g.add_argument("--laplacian", choices=["cotangent", "robust"], default=d.laplacian,
                   help="robust: tufted Laplacian for non-manifold meshes")
    g.add_argument("--rank-rule", choices=["area", "eigenvalues", "full"], default=d.rank_rule)
    g.add_argument("--mu", type=float, default=d.mu, help=f"data-term weight (default {d.mu})")
    g.add_argument("--max-iter", type=int, default=d.max_iter, help="MADMM iterations (descriptor solve)")
    g.add_argument("--starts", type=int, default=d.starts,
                   help=f"solver seeds, one candidate each (default {d.starts}); see --pick")
    g.add_argument("--coarse-k", type=int, action="append", dest="coarse_ks", metavar="K",
                   help="also start every seed from a K-function basis, refined and lifted to k "
                        "(repeatable; default none)")
    g.add_argument("--agreement", type=float, default=d.agreement,
                   help=f"with the objective pick, starts beyond two only if the first two maps differ by more "
                        f"than this (units of sqrt(full area); 0 = always every start; default {d.agreement})")
    g.add_argument("--pick", choices=["objective", "consensus"], default=d.pick,
                   help=f"winning candidate: lowest eq. 14 objective, or the map the others agree with "
                        f"(needs 3+ candidates; default {d.pick})")
    g.add_argument("--orientation-weight", type=float, default=d.orientation_weight,
                   help=f"weight of the orientation-preserving term, 0 = off (default {d.orientation_weight})")
    g.add_argument("--orientation-functions", type=int, default=d.orientation_functions,
                   help=f"descriptor directions the orientation term uses (default {d.orientation_functions})")
    g.add_argument("--refine-rounds", type=int, default=d.refine_rounds)
    g.add_argument("--shot-radius", type=float, default=d.shot_radius,
                   help="SHOT radius relative to sqrt(full area) (default: area and resolution rule)")
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--workers", type=int, choices=[0, 1, 2], default=d.workers,
                   help="processes per match: 2 prepares the shapes on two cores and solves the third start "
                        "beside the first two; 0 = auto (2 on a multi-core machine, 1 inside a batch worker)")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the eigenbasis cache")
    g.add_argument("--allow-disconnected", action="store_true",
                   help="accept meshes with several components (each gets its own spectrum)")


def _match_options(args: argparse.Namespace):
    from .matching import MatchOptions

    return MatchOptions(k=args.k, laplacian=args.laplacian, rank_rule=args.rank_rule, mu=args.mu,
                        max_iter=args.max_iter, starts=args.starts, coarse_ks=tuple(args.coarse_ks or ()),
                        pick=args.pick, agreement=args.agreement,
                        refine_rounds=args.refine_rounds,
                        orientation_weight=args.orientation_weight,
                        orientation_functions=args.orientation_functions,
                        shot_radius=args.shot_radius, seed=args.seed, cache=not args.no_cache,
                        allow_disconnected=args.allow_disconnected, workers=args.workers)


def _cmd_match(args: argparse.Namespace) -> int:
    from . import io
    from .matching import match_partial

    t0 = time.perf_counter()
    partial = io.read_mesh(args.partial)
    full = io.read_mesh(args.full)
    t_read = time.perf_counter() - t0
    result = match_partial(partial, full, _match_options(args))
    t1 = time.perf_counter()
    io.write_map(args.out, result.map)
    if args.corr:
        face, bary = io.vertex_map_to_corr(full.faces, result.map)
        io.write_corr(args.corr, face, bary)
    result.timings["io"] = t_read + time.perf_counter() - t1
    if args.report:
        report = result.report()
        report["partial"] = {"path": str(args.partial), "vertices": partial.n_vertices}
        report["full"] = {"path": str(args.full), "vertices": full.n_vertices}
        io.write_json(args.report, report)
    print(f"wrote {args.out} ({len(result.map)} matches, k={result.k}, r={result.rank}, "
          f"{result.timings['total']:.2f} s)")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    if args.suite == "shrec16-partial":
        return bench.run_shrec16_partial(args.data, args.out, _match_options(args),
                                         sets=args.sets, limit=args.limit, seed=args.pose_seed)
    if args.suite == "scaling":
        return bench.run_scaling(args.out, data=args.data, repeats=args.repeats)
    if args.suite == "faust-scans":
        return bench.run_faust_scans(args.data, args.out, pairs=args.pairs, seed=args.pose_seed,
                                     overrides=args.set, pose_shift=args.pose_shift)
    if args.suite == "speed":
        return bench.run_speed(args.data, args.out, repeats=args.repeats)
    raise AssertionError(args.suite)


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .config import load_pipeline
    from .pipeline import plan, run_pipeline

    config = load_pipeline(args.pipeline, args.set)
    out = Path(args.out or config.run.out or "out/run")
    if args.dry_run:
        for row in plan(config, out):
            state = "finished before (stages cached)" if row["finished_before"] else "to run"
            print(f"{row['scan']} -> {row['out']}: {state}")
        print(f"pipeline {args.pipeline} is valid")
        return 0
    results = run_pipeline(config, out, set(args.force or []))
    failed = 0
    for scan, report, error in results:
        if error:
            failed += 1
            print(f"scanmatch: error: {scan}: {error}", file=sys.stderr)
            continue
        target = Path(report["outputs"])
        line = f"{scan}: {report['seconds']:.1f} s -> {target}/mesh_to_template.map, scan_to_template.map, report.json"
        ev = report.get("evaluation")
        if ev:
            line += f"; mean geodesic error x100 {ev['error_direct_x100']:.2f} (direct)"
            if "error_symmetric_x100" in ev:
                line += f", {ev['error_symmetric_x100']:.2f} (symmetric)"
        print(line)
    if failed:
        print(f"scanmatch: {failed} of {len(results)} scans failed", file=sys.stderr)
        return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="scanmatch", description="Dense partial correspondence of 3D scans to a template.")
    parser.add_argument("--version", action="version", version=f"scanmatch {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("match", help="match a partial shape to a full shape")
    p.add_argument("partial", help="partial shape (OFF, PLY or OBJ mesh)")
    p.add_argument("full", help="full shape / template (OFF, PLY or OBJ mesh)")
    p.add_argument("--out", required=True, help="map file: one 0-based FULL vertex index per PARTIAL vertex")
    p.add_argument("--corr", help="also write a SHREC'16 .corr file (1-based triangle + barycentric)")
    p.add_argument("--report", help="write a JSON report (k, rank, iterations, timings)")
    _add_match_options(p)
    p.set_defaults(func=_cmd_match)

    b = sub.add_parser("bench", help="benchmarks on real data")
    b.add_argument("suite", choices=["shrec16-partial", "faust-scans", "scaling", "speed"])
    b.add_argument("--data", help="dataset folder (shrec16-partial: holds cuts/, holes/, null/)")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--sets", nargs="+", default=["cuts", "holes"], choices=["cuts", "holes"])
    b.add_argument("--limit", type=int, default=None, help="at most this many shapes per set (quick runs)")
    b.add_argument("--pose-seed", type=int, default=0, help="seed of the rigid motion applied to partial shapes")
    b.add_argument("--repeats", type=int, default=5, help="repeats for timing suites (median reported)")
    b.add_argument("--pairs", type=int, default=10, help="faust-scans: number of FAUST pairs")
    b.add_argument("--pose-shift", type=int, default=0,
                   help="faust-scans: scan other poses of the same people (hold-out pairs)")
    b.add_argument("--set", action="append", metavar="KEY.PATH=VALUE",
                   help="faust-scans: pipeline overrides (as in `scanmatch run`)")
    _add_match_options(b)
    b.set_defaults(func=_cmd_bench)

    r = sub.add_parser("run", help="run a YAML pipeline (raw scan -> mesh -> map to template)")
    r.add_argument("pipeline", help="pipeline file, e.g. pipelines/scan_to_template.yaml")
    r.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="override any config key")
    r.add_argument("--out", help="output folder (one sub-folder per scan in a batch)")
    r.add_argument("--dry-run", action="store_true", help="validate and show the plan, run nothing")
    r.add_argument("--force", action="append", metavar="STAGE", help="recompute STAGE and everything after it")
    r.set_defaults(func=_cmd_run)

    return parser


def main(argv: list[str] | None = None) -> int:
    from .errors import ScanmatchError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ScanmatchError as exc:
        print(f"scanmatch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scanmatch: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # last resort: one line, not a traceback
        if os.environ.get("SCANMATCH_DEBUG"):
            raise
        print(f"scanmatch: internal error: {type(exc).__name__}: {exc} (SCANMATCH_DEBUG=1 for details)",
              file=sys.stderr)
        return 1


def run() -> None:
    """The console script (and ``python -m scanmatch.cli``): :func:`main`, then exit at once.

    Every output is complete when main returns (files are written to a
    temporary name and renamed; child processes are joined), so the
    interpreter's teardown, which frees the run's arrays and modules one by
    one (~0.14 s after a 10k-vertex match here), is skipped.
    """
    code = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe or stream: nothing more can be reported
        code = code or 1
    os._exit(code)


if __name__ == "__main__":
    run()
