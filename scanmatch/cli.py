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
import typing
from typing import Any


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line with exit code 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(2, f"scanmatch: error: {message} (see `{self.prog} --help`)\n")


def _positive(text: str) -> int:
    """argparse type: a whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not at least 1")
    return value


def _fraction(text: str) -> float:
    """argparse type: a number strictly between 0 and 1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not between 0 and 1 (exclusive)")
    return value


def _flag(f) -> str:
    return f.metadata.get("cli") or "--" + f.name.replace("_", "-")


def add_option_flags(parser: argparse.ArgumentParser, options_class: type, title: str,
                     overrides: dict[str, Any] | None = None) -> None:
    """One flag per field of an options dataclass (see :mod:`scanmatch.options`).

    Flags are ``--name-with-dashes`` unless the field names another; a
    boolean gets ``--name`` and ``--no-name``; a tuple option
    is a repeatable flag. Fields whose ``cli`` metadata is ``""`` get none.
    Values are checked after parsing, by :func:`options_from_args`, with the
    library's own rules.
    """
    from .options import defaults, option_fields

    values = defaults(options_class, overrides)
    group = parser.add_argument_group(title)
    for f, hint in option_fields(options_class):
        if f.metadata.get("cli") == "":
            continue
        default = values[f.name]
        help_text = f.metadata["help"].replace("%", "%%")
        shown = ", ".join(map(str, default)) or "none" if isinstance(default, tuple) else default
        kwargs: dict[str, Any] = {"dest": f.name, "help": f"{help_text} (default: {shown})"}
        if hint is bool:
            # Both --name and --no-name, None when neither is given, so that the caller's defaults
            # stand (options_from_args): a command whose defaults differ (a bench running with the
            # pipeline's) can still be switched either way.
            name = _flag(f)
            kwargs.update(action=argparse.BooleanOptionalAction, default=None,
                          help=f"{help_text} (default: {'on' if default else 'off'})")
            group.add_argument("--" + name.removeprefix("--no-").removeprefix("--"), **kwargs)
            continue
        elif isinstance(default, tuple):
            kwargs.update(action="append", type=typing.get_args(hint)[0], metavar="N",
                          help=f"{help_text} (repeatable; default: {shown})")
        else:
            base = next((a for a in typing.get_args(hint) if a is not type(None)), hint)
            kwargs.update(type=base, metavar={int: "N", float: "X"}.get(base, "S"))
            if f.metadata.get("choices"):
                kwargs.update(choices=f.metadata["choices"], metavar=None)
        group.add_argument(_flag(f), **kwargs)
    parser.set_defaults(**{f.name: None for f, _ in option_fields(options_class)
                           if isinstance(values[f.name], tuple)})


def options_from_args(options_class: type, args: argparse.Namespace, overrides: dict[str, Any] | None = None):
    """The options dataclass from parsed flags (defaults where a flag was not given), validated.

    Raises:
        InputError: naming the first option outside its range (exit code 2).
    """
    from .options import check_options, defaults

    values = defaults(options_class, overrides)
    for name in values:
        given = getattr(args, name, None)
        if given is not None:
            values[name] = tuple(given) if isinstance(values[name], tuple) else given
    options = options_class(**values)
    check_options(options)
    return options


def _match_options(args: argparse.Namespace, defaults: dict | None = None):
    """The matcher options of the command line over ``defaults`` (the commands' own by default)."""
    from .options import COMMAND_DEFAULTS, MatchOptions

    return options_from_args(MatchOptions, args, COMMAND_DEFAULTS if defaults is None else defaults)


def _add_match_options(parser: argparse.ArgumentParser) -> None:
    from .options import COMMAND_DEFAULTS, MatchOptions

    add_option_flags(parser, MatchOptions, "matcher options", COMMAND_DEFAULTS)


def _cmd_match(args: argparse.Namespace) -> int:
    from . import io
    from .matching import match_partial

    options = _match_options(args)  # bad options fail before any file is read
    for flag in ("out", "corr", "report", "confidence"):  # and bad output paths before the work
        _check_output_path(getattr(args, flag), f"--{flag}")
    t0 = time.perf_counter()
    partial = io.read_mesh(args.partial)
    full = io.read_mesh(args.full)
    t_read = time.perf_counter() - t0
    result = match_partial(partial, full, options)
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
    if args.confidence and result.assessment is not None:
        io.write_values(args.confidence, result.assessment.vertex_confidence)
    sure = f", confidence {result.assessment.score:.2f}" if result.assessment is not None else ""
    print(f"wrote {args.out} ({len(result.map)} matches, k={result.k}, r={result.rank}{sure}, "
          f"{result.timings['total']:.2f} s)")
    assessment = result.assessment.report() if result.assessment is not None else None
    return EXIT_FLAGGED if _warn_if_flagged(str(args.partial), assessment) and args.strict else 0


#: Exit code of ``--strict`` when a map is probably wrong (2 stays bad input, 1 an internal error).
EXIT_FLAGGED = 3


def _warn_if_flagged(name: str, confidence: dict | None) -> bool:
    """One warning line for a map flagged as probably wrong; whether it was."""
    if not confidence or not confidence.get("flagged"):
        return False
    print(f"scanmatch: warning: {name}: the map is probably wrong (confidence {confidence['score']:.2f}): "
          f"{'; '.join(confidence['reasons'])}", file=sys.stderr)
    return True


def _check_output_path(path: str | None, flag: str) -> None:
    """Raise InputError when a file cannot be written at ``path`` (a folder there, or no folder for it)."""
    from pathlib import Path

    from .errors import InputError

    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise InputError(f"{flag} {path}: is a folder; give a file name")
    if not target.parent.is_dir():
        raise InputError(f"{flag} {path}: the folder {target.parent} does not exist")


def _cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    if args.methods and args.suite not in ("shrec16-partial", "part-to-part", "scaling"):
        from .errors import InputError

        raise InputError(f"--methods is for shrec16-partial, part-to-part and scaling, not {args.suite}")
    if args.suite == "scaling" and args.methods:
        from .comparison import parse_methods, runtime_curve

        runtime_curve(args.data, args.out, parse_methods(args.methods), _match_options(args), args.shapes,
                      args.orders)
        return 0
    if args.orders != 1:
        from .errors import InputError

        raise InputError("--orders is for scaling with --methods")
    if args.half and (args.suite != "shrec16-partial" or args.methods):
        from .errors import InputError

        raise InputError("--half is for shrec16-partial without --methods")
    if args.remesh and (args.suite != "shrec16-partial" or args.methods):
        from .errors import InputError

        raise InputError("--remesh is for shrec16-partial without --methods")
    if args.symmetry != "given" and args.suite != "faust-scans":
        from .errors import InputError

        raise InputError("--symmetry is for faust-scans")
    if args.suite == "shrec16-partial" and args.methods:
        from .comparison import compare_methods, parse_methods, shrec16_scored_pairs

        compare_methods(shrec16_scored_pairs(args.data, args.sets, args.limit, args.stride, args.pose_seed),
                        parse_methods(args.methods), _match_options(args), args.out, "SHREC'16 partial")
        return 0
    if args.suite == "part-to-part":
        from .comparison import compare_methods, parse_methods, part_to_part_pairs

        compare_methods(part_to_part_pairs(args.data, args.limit), parse_methods(args.methods or "fspm-p2p"),
                        _match_options(args), args.out, "FAUST part-to-part")
        return 0
    if args.suite == "shrec16-partial":
        return bench.run_shrec16_partial(args.data, args.out, _match_options(args),
                                         sets=args.sets, limit=args.limit, seed=args.pose_seed,
                                         stride=args.stride, half=args.half, remesh=args.remesh)
    if args.suite == "shrec16-topology":
        from .options import PIPELINE_MATCH_DEFAULTS

        # Whole bodies with glued parts, as the scan pipeline's reconstructions are: its matcher's settings.
        return bench.run_shrec16_topology(args.data, args.out, _match_options(args, PIPELINE_MATCH_DEFAULTS),
                                          limit=args.limit, seed=args.pose_seed)
    if args.suite == "scaling":
        return bench.run_scaling(args.out, data=args.data, repeats=args.repeats)
    if args.suite == "faust-scans":
        return bench.run_faust_scans(args.data, args.out, overrides=args.set,
                                     give_symmetry=args.symmetry == "given")
    if args.suite == "speed":
        return bench.run_speed(args.data, args.out, repeats=args.repeats)
    if args.suite == "texture":
        return bench.run_texture(args.data, args.out, overrides=args.set)
    if args.suite == "batch":
        return bench.run_batch(args.data, args.out, count=args.limit, overrides=args.set)
    if args.suite == "flag":
        return bench.run_flag_check([d for d in (args.data or "").split(",") if d], args.out)
    if args.suite == "tracking":
        from .tracking_bench import run_tracking

        return run_tracking(args.data, args.out, limit=args.limit, independent=args.independent, overrides=args.set,
                            cold_every=args.cold_every)
    raise AssertionError(args.suite)


def _cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .config import load_pipeline
    from .pipeline import map_confidence, plan, run_pipeline

    config = load_pipeline(args.pipeline, [*(args.set or []), *_run_flag_overrides(args)])
    if args.print_config:
        import yaml

        if "frames" in config.inputs.model_fields_set:  # a sequence pipeline: its frames' own defaults
            from .sequence import sequence_config

            config = sequence_config(config)
        print(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), end="")
        return 0
    out = Path(args.out or config.run.out or "out/run")
    if config.inputs.frames is not None:
        return _run_sequence(config, out, args)
    if args.dry_run:
        for row in plan(config, out):
            state = {"skip": "finished before: skipped", "rerun": "to run (cached stages reused)",
                     "run": "to run"}[row["state"]]
            print(f"{row['scan']} -> {row['out']}: {state}")
        print(f"pipeline {args.pipeline} is valid")
        return 0
    counts = {"failed": 0, "flagged": 0}

    def print_result(result: tuple[str, dict | None, str | None]) -> None:
        """One scan's lines, printed as it finishes."""
        scan, report, error = result
        if error:
            counts["failed"] += 1
            print(f"scanmatch: error: {scan}: {error}", file=sys.stderr, flush=True)
            return
        for warning in report.get("warnings", []):
            print(f"scanmatch: warning: {scan}: {warning}", file=sys.stderr)
        counts["flagged"] += _warn_if_flagged(scan, map_confidence(report["stages"]))
        target = Path(report["outputs"])
        line = f"{scan}: {report['seconds']:.1f} s -> {target}/mesh_to_template.map, scan_to_template.map, report.json"
        ev = report.get("evaluation")
        if ev:
            line += f"; mean geodesic error x100 {ev['error_direct_x100']:.2f} (direct)"
            if "error_symmetric_x100" in ev:
                line += f", {ev['error_symmetric_x100']:.2f} (symmetric)"
        print(line, flush=True)

    force = set(args.force or [])
    results = run_pipeline(config, out, force=force, show_progress=args.progress or sys.stderr.isatty(),
                           on_result=print_result)
    if len(results) > 1:
        print(f"batch table: {out / 'batch.csv'}")
    if counts["failed"]:
        print(f"scanmatch: {counts['failed']} of {len(results)} scans failed", file=sys.stderr)
        return 2
    return EXIT_FLAGGED if counts["flagged"] and args.strict else 0


def _run_flag_overrides(args: argparse.Namespace) -> list[str]:
    """``run.*`` overrides from the ``--executor`` and ``--scheduler`` flags of ``scanmatch run``."""
    import json

    return [f"run.{key}={json.dumps(value)}" for key, value in
            (("executor", args.executor), ("scheduler", args.scheduler)) if value is not None]


def _add_run_section_flags(parser: argparse.ArgumentParser) -> None:
    """``--executor`` and ``--scheduler``: the pipeline's ``run`` keys, with their help and choices
    (defaults: the pipeline file's, else the schema's)."""
    from .options import EXECUTORS, RUN_KEY_HELP

    parser.add_argument("--executor", choices=EXECUTORS, default=None,
                        help=f"run.executor: {RUN_KEY_HELP['executor']} (default: the pipeline's)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help=f"run.scheduler: {RUN_KEY_HELP['scheduler']}")


def _megabytes(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def _cmd_cache(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .errors import InputError
    from .stage_cache import cache_usage, parse_date, prune

    root = Path(args.dir)
    if not root.is_dir():
        raise InputError(f"{root}: no such output folder")
    if args.action == "show":
        usage = cache_usage(root)
        for scan in usage["scans"]:
            stages = ", ".join(f"{name} {_megabytes(n)}" for name, n in sorted(scan["stages"].items()))
            print(f"{scan['out']}: {_megabytes(scan['bytes'])} in {scan['files']} files ({stages})"
                  f"{'' if scan['finished'] else ' [not finished]'}")
        count = len(usage["scans"])
        per_scan = f", {_megabytes(usage['bytes_per_scan'])} per scan" if count else ""
        print(f"{count} scan folders, {_megabytes(usage['total_bytes'])} of stage cache"
              f"{per_scan}")
        return 0
    older = parse_date(args.older_than) if args.older_than else None
    done = prune(root, keep_final=args.keep_final, older_than=older, dry_run=args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    print(f"{verb} {done['files']} stage files ({_megabytes(done['bytes'])}), kept {done['kept_files']}; "
          f"final outputs untouched")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from . import io, pictures
    from .errors import InputError

    _check_output_path(args.out, "--out")
    folder = Path(args.dir)
    sequence = (folder / "tracks.npz").is_file()
    suffix = ".mp4" if sequence else ".png"
    if args.out and Path(args.out).suffix.lower() != suffix:
        kind = "a sequence is drawn as a video" if sequence else "a scan is drawn as a picture"
        raise InputError(f"--out {args.out}: {kind}; give a {suffix} file name")
    if sequence:
        path = pictures.write_tracking_video(folder, args.out)
    else:
        run = pictures.read_scan_run(folder)
        path = Path(args.out) if args.out else folder / "contact_sheet.png"
        io.write_png(path, pictures.sheet_of_run(run, title=folder.resolve().name))
    print(path)
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from pathlib import Path

    from . import pictures

    _check_output_path(args.out, "--out")
    print(pictures.write_viewer(Path(args.dir), args.out))
    return 0


def _run_sequence(config, out, args: argparse.Namespace) -> int:
    """``scanmatch run`` of a sequence pipeline (``inputs.frames`` set)."""
    from .sequence import resolve_frames, run_sequence

    if args.dry_run:
        frames = resolve_frames(config.inputs.frames)
        print(f"{len(frames)} frames, in this order: {', '.join(f.name for f in frames[:5])}"
              f"{', ...' if len(frames) > 5 else ''} -> {out}")
        print(f"pipeline {args.pipeline} is valid")
        return 0
    report = run_sequence(config, out, force=set(args.force or []), show_progress=args.progress or sys.stderr.isatty())
    for row in report["per_frame"]:
        if "error" in row:
            print(f"scanmatch: error: {row['scan']}: {row['error']}", file=sys.stderr)
        elif row["flagged"]:
            print(f"scanmatch: warning: {row['scan']}: its map is probably wrong (confidence score "
                  f"{row['confidence_score']})", file=sys.stderr)
    consistency = report["temporal_consistency"]
    print(f"{report['frames']} frames in {report['seconds']:.1f} s (median {report['median_seconds_per_frame']} s "
          f"per frame; {report['frames_re_solved']} re-solved, {report['frames_flagged']} flagged) -> "
          f"{out}/tracks.npz, tracks.pc2, report.json; jitter x100 {consistency['mean_jitter_x100']}")
    if report["frames_failed"]:
        print(f"scanmatch: {report['frames_failed']} of {report['frames']} frames failed", file=sys.stderr)
        return 2
    return EXIT_FLAGGED if report["frames_flagged"] and args.strict else 0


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
    p.add_argument("--report", help="write a JSON report (k, rank, iterations, timings, confidence)")
    p.add_argument("--confidence", help="write the per-vertex confidence of the map (one value in [0, 1] per "
                                        "PARTIAL vertex)")
    p.add_argument("--strict", action="store_true",
                   help=f"exit with code {EXIT_FLAGGED} when the map is flagged as probably wrong (a warning "
                        f"line is printed either way)")
    _add_match_options(p)
    p.set_defaults(func=_cmd_match)

    b = sub.add_parser("bench", help="benchmarks on real data")
    b.add_argument("suite", choices=["shrec16-partial", "shrec16-topology", "faust-scans", "scaling", "speed",
                                     "part-to-part", "texture", "batch", "tracking", "flag"])
    b.add_argument("--data", help="dataset folder (shrec16-partial, speed, scaling: the SHREC'16 folder with "
                                  "cuts/, holes/, null/; shrec16-topology: the TOPKIDS folder with kid00.off, "
                                  "kidXX.off, kidXX_ref.txt, kidXX_sym.txt; faust-scans, texture: pair folders made "
                                  "by data_tools.faust_scans; part-to-part: pair folders made by "
                                  "data_tools.faust_cuts; batch: a folder made by data_tools.batch_scans; "
                                  "tracking: a sequence folder made by data_tools.sequence; flag: finished faust-scans "
                                  "and shrec16-topology output folders, comma-separated)")
    b.add_argument("--independent", type=int, default=3,
                   help="tracking: frames also run as independent scans, for the throughput comparison")
    b.add_argument("--cold-every", type=int, default=1,
                   help="tracking: the cold run solves every n-th frame only (warm and cold compared on those)")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--sets", nargs="+", default=["cuts", "holes"], choices=["cuts", "holes"])
    b.add_argument("--limit", type=int, default=None,
                   help="at most this many shapes per set, or kids for shrec16-topology (quick runs); batch: "
                        "the number of scans (default 20)")
    b.add_argument("--methods", help="shrec16-partial, part-to-part: compare these methods (comma-separated, "
                                     "e.g. fspm,pfm,jad,fmap) on the same pairs, scored alike; scaling: "
                                     "their runtime against the vertex count (Figure 13)")
    b.add_argument("--shapes", nargs="+", default=None, metavar="SET/SHAPE",
                   help="scaling --methods: these SHREC'16 parts (e.g. holes/holes_dog_shape_1; default "
                        "cuts/cuts_david_shape_1)")
    b.add_argument("--orders", type=_positive, default=1, metavar="N",
                   help="scaling --methods: match every level N times, as given and then with the vertices "
                        "in other random orders, and report the mean error per level over them")
    b.add_argument("--stride", type=int, default=1,
                   help="every STRIDE-th shape of each set only (a spread-out subset for slow methods)")
    b.add_argument("--half", choices=["odd", "even"], default=None,
                   help="shrec16-partial: only the shapes with odd (or even) numbers in every class, to tune on "
                        "one half and check on the other (each shape moved as in the full run)")
    b.add_argument("--remesh", type=_fraction, default=None, metavar="FRACTION",
                   help="shrec16-partial: match quadric-decimated copies of both shapes with about this fraction "
                        "of their vertices (another triangulation of the same surfaces), scored on the originals")
    b.add_argument("--pose-seed", type=int, default=0,
                   help="seed of the rigid motion applied to partial shapes (shrec16-partial, shrec16-topology)")
    b.add_argument("--symmetry", choices=["given", "detected"], default="given",
                   help="faust-scans: give the pipeline each pair's template symmetry (given), or let it detect "
                        "its own as it does for a user without one (detected; scored with the true one)")
    b.add_argument("--repeats", type=int, default=5, help="repeats for timing suites (median reported)")
    b.add_argument("--set", action="append", metavar="KEY.PATH=VALUE",
                   help="faust-scans, texture, batch: pipeline overrides (as in `scanmatch run`)")
    _add_match_options(b)
    b.set_defaults(func=_cmd_bench)

    r = sub.add_parser("run", help="run a YAML pipeline (raw scan -> mesh -> map to template)")
    r.add_argument("pipeline", help="pipeline file, or the name of a shipped one (scan_to_template)")
    r.add_argument("--set", action="append", metavar="KEY.PATH=VALUE", help="override any config key")
    r.add_argument("--out", help="output folder (one sub-folder per scan in a batch)")
    r.add_argument("--dry-run", action="store_true", help="validate and show the plan, run nothing")
    r.add_argument("--strict", action="store_true",
                   help=f"exit with code {EXIT_FLAGGED} when a map is flagged as probably wrong")
    r.add_argument("--progress", action="store_true",
                   help="progress bars on stderr even when it is not a terminal (they are drawn on a terminal anyway)")
    r.add_argument("--print-config", action="store_true",
                   help="print the full effective configuration (every key, defaults included) as YAML and exit")
    r.add_argument("--force", action="append", metavar="STAGE", nargs="?", const="load",
                   help="recompute STAGE and everything after it (alone: every stage); a batch then reruns the "
                        "scans it finished before instead of skipping them")
    _add_run_section_flags(r)
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("cache", help="show or prune the stage caches of a run's output folder")
    c.add_argument("action", choices=["show", "prune"])
    c.add_argument("dir", help="output folder (a batch's or one scan's)")
    c.add_argument("--keep-final", action="store_true",
                   help="prune: keep the stages each finished scan's outputs come from (a rerun recomputes "
                        "nothing); delete intermediate and superseded ones")
    c.add_argument("--older-than", metavar="DATE", help="prune: only files written before DATE (2026-12-01)")
    c.add_argument("--dry-run", action="store_true", help="prune: say what would be deleted, delete nothing")
    c.set_defaults(func=_cmd_cache)
    d = sub.add_parser("render", help="pictures of a run folder: contact_sheet.png (one scan) or tracks.mp4 "
                                      "(a sequence: the folder holds tracks.npz)")
    d.add_argument("dir", help="a run folder written by `scanmatch run`")
    d.add_argument("--out", help="the picture's path (default DIR/contact_sheet.png or DIR/tracks.mp4)")
    d.set_defaults(func=_cmd_render)

    v = sub.add_parser("view", help="write a self-contained HTML page to look at a run folder in a browser "
                                    "(orbit, pick a point to see its match, step through frames)")
    v.add_argument("dir", help="a run folder written by `scanmatch run` (one scan, or a sequence with tracks.npz)")
    v.add_argument("--out", help="the page's path (default DIR/view.html)")
    v.set_defaults(func=_cmd_view)


    return parser


class Terminated(BaseException):
    """SIGTERM (or SIGHUP) received: unwinds like Ctrl-C, so every ``with`` block ends its child processes."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(signum)


def main(argv: list[str] | None = None) -> int:
    import signal

    from .errors import ScanmatchError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already printed in one line
        return exc.code if isinstance(exc.code, int) else 2
    handlers = {}
    try:
        for signum in (signal.SIGTERM, signal.SIGHUP):
            handlers[signum] = signal.signal(signum, _raise_terminated)
    except ValueError:  # not the main thread (an embedding program): its own handlers stay
        pass
    try:
        return int(args.func(args) or 0)
    except ScanmatchError as exc:
        print(f"scanmatch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scanmatch: interrupted", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"scanmatch: terminated by signal {exc.signum}", file=sys.stderr)
        return 128 + exc.signum
    except Exception as exc:  # last resort: one line, not a traceback
        if os.environ.get("SCANMATCH_DEBUG"):
            raise
        print(f"scanmatch: internal error: {type(exc).__name__}: {exc} (SCANMATCH_DEBUG=1 for details)",
              file=sys.stderr)
        return 1
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)


def run() -> None:
    """The console script (and ``python -m scanmatch.cli``): :func:`main`, then exit at once.

    Every output is complete when main returns (files are written to a
    temporary name and renamed; child processes are joined), so the
    interpreter's teardown, which frees the run's arrays and modules one by
    one, is skipped: it costs a noticeable share of a small match and saves nothing.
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
