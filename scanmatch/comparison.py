"""Several matching methods side by side on one benchmark, scored by one evaluator.

``scanmatch bench shrec16-partial --methods fspm,pfm,jad,fmap`` and the
part-to-part suite land here. Every method gets the same pairs, the same
rigid motions, the same prepared inputs (:func:`scanmatch.matching.match_partial`
with ``method`` set) and the same scoring; the outputs are the paper's
Figure 10 (cumulative curves per method), Figure 11 (mean error against the
fraction of missing area) and a table with the direct error (a left/right
flip counts as an error) beside the symmetric one (the Princeton protocol,
which forgives it), the flipped shapes and the time per pair.
"""

from __future__ import annotations

import dataclasses
import re
import statistics
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import evaluation as ev
from . import io
from .errors import InputError
from .matching import MatchOptions, match_partial
from .mesh import Mesh, reordered, surface_area
from .options import MATCH_METHODS

#: Upper edges of Figure 11's bins of missing area (fraction of the full shape).
MISSING_AREA_BINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
THRESHOLDS = np.linspace(0.0, 0.25, 101)


def parse_methods(text: str | None) -> list[str]:
    """``"fspm,pfm"`` -> ["fspm", "pfm"] (None: [])."""
    if not text:
        return []
    methods = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in methods if m not in MATCH_METHODS]
    if unknown or not methods:
        raise InputError(f"--methods: unknown method {', '.join(unknown) or repr(text)}; choose from "
                         f"{', '.join(MATCH_METHODS)}")
    return list(dict.fromkeys(methods))


@dataclass
class ScoredPair:
    """One benchmark pair: the part (already moved), the full shape, and how to score a map of it.

    Attributes:
        group: the pair's set (``cuts``, ``holes``, ``part-to-part``).
        name: the pair's name.
        partial, full: the meshes.
        score: ``map (p,) -> (direct (p,), symmetric-forgiven (p,), flipped)`` errors.
        missing_area: 1 - area(part) / area(full).
    """

    group: str
    name: str
    partial: Mesh
    full: Mesh
    score: object
    missing_area: float


def barycentric_scorer(geo: np.ndarray, full: Mesh, gt: tuple[np.ndarray, np.ndarray],
                       sym: tuple[np.ndarray, np.ndarray] | None):
    """The SHREC'16 scorer of one pair: direct errors, the better of direct and mirrored, flipped."""
    full_area = surface_area(full.vertices, full.faces)

    def score(match: np.ndarray):
        direct = ev.point_errors(geo, full.faces, match, *gt, full_area)
        mirrored = None if sym is None else ev.point_errors(geo, full.faces, match, *sym, full_area)
        forgiven, flipped = ev.symmetric_best(direct, mirrored)
        return direct, forgiven, flipped

    return score


def compare_methods(pairs: Iterable[ScoredPair], methods: list[str], options: MatchOptions, out: str,
                    title: str) -> dict:
    """Run every method on every pair, score, and write the tables and figures into ``out``.

    Writes ``per_pair.csv`` (one row per pair and method), ``summary.json``,
    ``summary.txt``, ``cumulative_<group>.png`` (Figure 10, per group) and
    ``missing_area.png`` (Figure 11).

    Returns:
        The summary: per method and group, the mean direct and forgiven
        errors x100 (mean over pairs of the per-pair mean), fractions under
        0.05 / 0.10, flipped pairs and the median seconds per pair.
    """
    from tqdm import tqdm

    from .bench import write_rows_csv

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    errors: dict[tuple[str, str], list[np.ndarray]] = {}
    pairs = list(pairs)
    bar = tqdm(total=len(pairs) * len(methods), desc=title, unit="match", file=sys.stderr)
    for pair in pairs:
        for method in methods:
            bar.set_postfix_str(f"{pair.name} {method}")
            result = match_partial(pair.partial, pair.full, dataclasses.replace(options, method=method))
            direct, forgiven, flipped = pair.score(result.map)
            rows.append({"group": pair.group, "pair": pair.name, "method": method,
                         "vertices": pair.partial.n_vertices, "missing_area": round(pair.missing_area, 4),
                         "rank": result.rank, "error_direct": float(np.nanmean(direct)),
                         "error": float(np.nanmean(forgiven)), "flipped": bool(flipped),
                         "seconds": round(result.timings["total"], 3),
                         "solver_refine_s": round(result.timings.get("solver", 0.0)
                                                  + result.timings.get("refine", 0.0), 3)})
            errors.setdefault((method, pair.group), []).append(forgiven[np.isfinite(forgiven)])
            errors.setdefault((method, f"{pair.group} direct"), []).append(direct[np.isfinite(direct)])
            bar.update()
        write_rows_csv(out_dir / "per_pair.csv", rows)  # after every pair: an interrupted run keeps its rows
    bar.close()
    write_rows_csv(out_dir / "per_pair.csv", rows)
    summary = {"options": dataclasses.asdict(options), "methods": methods,
               "pairs": sorted({(r["group"], r["pair"]) for r in rows}), "results": {}}
    for method in methods:
        for group in dict.fromkeys(r["group"] for r in rows):
            members = [r for r in rows if r["method"] == method and r["group"] == group]
            pooled = np.concatenate(errors[(method, group)])
            summary["results"].setdefault(method, {})[group] = {
                "pairs": len(members),
                "mean_direct_x100": round(100 * float(np.mean([r["error_direct"] for r in members])), 2),
                "mean_error_x100": round(100 * float(np.mean([r["error"] for r in members])), 2),
                "under_0.05": round(float((pooled <= 0.05).mean()), 4),
                "under_0.10": round(float((pooled <= 0.10).mean()), 4),
                "flipped": int(sum(r["flipped"] for r in members)),
                "median_seconds": round(statistics.median(r["seconds"] for r in members), 3),
                "median_solver_refine_s": round(statistics.median(r["solver_refine_s"] for r in members), 3),
            }
    io.write_json(out_dir / "summary.json", summary)
    text = summary_text(summary)
    with io.atomic_write(out_dir / "summary.txt", "w") as fh:
        fh.write(text)
    for group in dict.fromkeys(r["group"] for r in rows):
        curves = {f"{m} ({summary['results'][m][group]['mean_error_x100']:.1f})":
                  (THRESHOLDS, ev.cumulative_curve(np.concatenate(errors[(m, group)]), THRESHOLDS))
                  for m in methods}
        curves.update({f"{m} direct ({summary['results'][m][group]['mean_direct_x100']:.1f})":
                       (THRESHOLDS, ev.cumulative_curve(np.concatenate(errors[(m, f'{group} direct')]),
                                                        THRESHOLDS)) for m in methods})
        ev.plot_cumulative_curves(curves, out_dir / f"cumulative_{group}.png", f"{title}: {group}")
    plot_missing_area(rows, methods, out_dir / "missing_area.png", title)
    print(text, end="")
    print(f"wrote {out_dir}/per_pair.csv, summary.json, summary.txt, cumulative_*.png, missing_area.png")
    return summary


def summary_text(summary: dict) -> str:
    """The summary as a fixed-width table (one row per method and group)."""
    lines = [f"{'method':10s} {'group':14s} {'pairs':>5s} {'direct':>7s} {'forgiven':>8s} {'<0.05':>6s} "
             f"{'<0.10':>6s} {'flipped':>7s} {'s/pair':>7s} {'solve s':>7s}"]
    for method, groups in summary["results"].items():
        for group, s in groups.items():
            lines.append(f"{method:10s} {group:14s} {s['pairs']:5d} {s['mean_direct_x100']:7.2f} "
                         f"{s['mean_error_x100']:8.2f} {s['under_0.05']:6.3f} {s['under_0.10']:6.3f} "
                         f"{s['flipped']:7d} {s['median_seconds']:7.2f} {s['median_solver_refine_s']:7.2f}")
    return "\n".join(lines) + "\n"


def missing_area_curve(rows: list[dict], method: str) -> tuple[np.ndarray, np.ndarray]:
    """Figure 11's points for one method: bin centres (%) and the mean forgiven error of the
    method's pairs in each bin of missing area (empty bins left out)."""
    lower, centres, means = 0.0, [], []
    for upper in MISSING_AREA_BINS:
        errs = [r["error"] for r in rows if r["method"] == method and lower <= r["missing_area"] < upper]
        if errs:
            centres.append(50.0 * (lower + upper))
            means.append(float(np.mean(errs)))
        lower = upper
    return np.array(centres), np.array(means)


def plot_missing_area(rows: list[dict], methods: list[str], path: Path, title: str) -> None:
    """Figure 11: mean geodesic error against the percentage of missing area, one line per method."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 4.0), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for method in methods:
        x, y = missing_area_curve(rows, method)
        ax.plot(x, y, marker="o", linewidth=2.0, label=method)
    ax.set_xlabel("% missing area")
    ax.set_ylabel("Mean geodesic error")
    ax.set_title(f"{title}: error vs partiality")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    fig.tight_layout()
    with io.atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")


def shrec16_scored_pairs(data: str | None, sets: list[str] | None, limit: int | None, stride: int,
                         seed: int) -> Iterator[ScoredPair]:
    """The SHREC'16 partial pairs (every ``stride``-th of each set, at most ``limit`` per set), each
    part moved by the same seeded rigid motion as ``bench shrec16-partial``."""
    from .bench import _rigid_motion, shrec16_pairs

    if not data:
        raise InputError("--data is required for shrec16-partial (folder with cuts/, holes/, null/)")
    if stride < 1:
        raise InputError(f"--stride must be >= 1, got {stride}")
    pairs = shrec16_pairs(Path(data), sets or ["cuts", "holes"])
    geodesics: dict[str, np.ndarray] = {}
    taken: dict[str, int] = {}
    for i, (set_name, cls, partial_path, null_path) in enumerate(pairs):
        position = sum(1 for p in pairs[:i] if p[0] == set_name)
        if position % stride or (limit and taken.get(set_name, 0) >= limit):
            continue
        taken[set_name] = taken.get(set_name, 0) + 1
        full = io.read_mesh(null_path)
        if cls not in geodesics:
            geodesics[cls] = ev.cached_geodesic_matrix(full.vertices, full.faces)
        partial = io.read_mesh(partial_path)
        gt = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt"))
        sym = io.read_baryc_gt(partial_path.with_suffix(".baryc_gt_sym"))
        # The same motion as run_shrec16_partial gives this pair (its index in the full list).
        R, t = _rigid_motion(seed * 100003 + i)
        moved = Mesh(partial.vertices @ R.T + t, partial.faces, name=partial.name)
        ratio = surface_area(partial.vertices, partial.faces) / surface_area(full.vertices, full.faces)
        yield ScoredPair(set_name, partial_path.stem, moved, full,
                         barycentric_scorer(geodesics[cls], full, gt, sym), 1.0 - ratio)


#: The files of one part-to-part pair folder (``python -m data_tools.faust_cuts`` writes them).
PART_PAIR_FILES = ("a.ply", "b.ply", "b_full.ply", "b_vertices.map", "gt.map", "gt_sym.map")


def vertex_scorer(geo: np.ndarray, full_area: float, part_b_vertices: np.ndarray, gt: np.ndarray,
                  gt_sym: np.ndarray):
    """The part-to-part scorer: a map of part A onto part B is scored on the whole of B.

    Args:
        geo: (n, n) geodesics of the uncut B; full_area: its area.
        part_b_vertices: (p_b,) each part-B vertex's index on the uncut B.
        gt, gt_sym: (p_a,) each part-A vertex's uncut-B vertex (direct, mirrored); only the
            A vertices whose ground truth lies on part B are scored.
    """
    on_b = np.zeros(geo.shape[0], dtype=bool)
    on_b[part_b_vertices] = True
    direct_gt, mirrored_gt = np.where(on_b[gt], gt, -1), np.where(on_b[gt_sym], gt_sym, -1)

    def score(match: np.ndarray):
        pred = part_b_vertices[match]
        direct = ev.vertex_gt_errors(geo, pred, direct_gt, full_area)
        forgiven, flipped = ev.symmetric_best(direct, ev.vertex_gt_errors(geo, pred, mirrored_gt, full_area))
        return direct, forgiven, flipped

    return score


def part_to_part_pairs(data: str | None, limit: int | None = None) -> Iterator[ScoredPair]:
    """The pair folders of a part-to-part benchmark folder, in name order (at most ``limit``)."""
    if not data:
        raise InputError("--data is required for part-to-part (a folder made by python -m data_tools.faust_cuts)")
    folder = Path(data)
    folders = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    if not folders:
        raise InputError(f"{folder}: no pair folders (make them with `python -m data_tools.faust_cuts --out "
                         f"{folder}`)")
    for pair_dir in folders[:limit] if limit else folders:
        missing = [name for name in PART_PAIR_FILES if not (pair_dir / name).is_file()]
        if missing:
            raise InputError(f"{pair_dir}: a part-to-part pair needs {', '.join(PART_PAIR_FILES)}; missing "
                             f"{', '.join(missing)}")
        part_a, part_b, full_b = (io.read_mesh(pair_dir / name) for name in PART_PAIR_FILES[:3])
        b_vertices = io.read_map(pair_dir / "b_vertices.map", part_b.n_vertices, full_b.n_vertices)
        gt, gt_sym = (io.read_map(pair_dir / name, part_a.n_vertices, full_b.n_vertices)
                      for name in ("gt.map", "gt_sym.map"))
        full_area = surface_area(full_b.vertices, full_b.faces)
        geo = ev.cached_geodesic_matrix(full_b.vertices, full_b.faces)
        yield ScoredPair("part-to-part", pair_dir.name, part_a, part_b,
                         vertex_scorer(geo, full_area, b_vertices, gt, gt_sym),
                         1.0 - surface_area(part_a.vertices, part_a.faces) / full_area)


#: Subdivision levels of the runtime curve (4^level times the vertices), and the last one each method runs:
#: PFM's part step is vertex-sized, so its densest level would take most of an hour.
RUNTIME_LEVELS = (0, 1, 2)
RUNTIME_MAX_LEVEL = {"pfm": 1}


#: The SHREC'16 shapes of the runtime curve by default (paths under the data folder, without ``.off``).
RUNTIME_SHAPES = ("cuts/cuts_david_shape_1",)


def runtime_curve(data: str | None, out: str, methods: list[str], options: MatchOptions,
                  shapes: Sequence[str] | None = None, orders: int = 1) -> dict:
    """Figure 13: each method's time per match against the vertex count, with the accuracy kept.

    Each SHREC'16 pair of ``shapes`` (default :data:`RUNTIME_SHAPES`; e.g.
    ``holes/holes_dog_shape_1``) against its null shape, loop-midpoint
    subdivided 0, 1 and 2 times (10k to 160k vertices: only the vertex
    count changes, and the original vertices keep their indices). Every
    match is a fresh :func:`~scanmatch.matching.match_partial` without the
    eigenbasis cache, timed per stage. Its error is measured on the original
    part vertices, each matched full vertex taken to its nearest original
    one, so every level is scored on the same ground truth (the ground truth
    itself, carried to the nearest fine vertex, scores as it does at 10k).

    With ``orders`` > 1 every level is matched that many times: as given,
    then with both meshes' vertices and faces in other random orders
    (:func:`~scanmatch.mesh.reordered`; the map is put back in the given
    order). The same surfaces and triangulations, but the matcher's samples,
    sources and starts are drawn anew, and a dense pair's working copies
    come out another way where collapse costs tie: the spread of a level's
    error over orders is what one match of it is worth, and the means per
    level (``mean_direct_x100_by_level``) are what compare across levels.
    Writes ``runtime.json`` and ``runtime.png`` into ``out``.
    """
    from scipy.spatial import cKDTree

    from .bench import _rigid_motion
    from .mesh import subdivide

    folder = Path(data) if data else None
    if folder is None or not (folder / "null").is_dir():
        raise InputError("--data is required for scaling (the SHREC'16 partial folder, holding null/)")
    rows = []
    summary: dict = {"pairs": []}
    for shape in shapes or RUNTIME_SHAPES:
        part_path = folder / f"{shape}.off"
        match = re.match(r"(cuts|holes)_(\w+?)_shape_\d+$", part_path.stem)
        if not part_path.is_file() or not match:
            raise InputError(f"{part_path}: not a SHREC'16 partial shape (e.g. cuts/cuts_david_shape_1)")
        null_path = folder / "null" / f"{match.group(2)}.off"
        part, full = io.read_mesh(part_path), io.read_mesh(null_path)
        score = barycentric_scorer(ev.cached_geodesic_matrix(full.vertices, full.faces), full,
                                   io.read_baryc_gt(part_path.with_suffix(".baryc_gt")),
                                   io.read_baryc_gt(part_path.with_suffix(".baryc_gt_sym")))
        pair = f"{part_path.stem} -> {null_path.stem}"
        summary["pairs"].append(pair)
        R, t = _rigid_motion(0)
        original = cKDTree(full.vertices)
        for level in RUNTIME_LEVELS:
            fine_part = Mesh(*subdivide(part.vertices @ R.T + t, part.faces, level), name=f"part-x{4 ** level}")
            fine_full = Mesh(*subdivide(full.vertices, full.faces, level), name=f"{null_path.stem}-x{4 ** level}")
            for method in methods:
                if level > RUNTIME_MAX_LEVEL.get(method, max(RUNTIME_LEVELS)):
                    continue
                for order_seed in range(orders):
                    row = _runtime_row(fine_part, fine_full, dataclasses.replace(options, method=method, cache=False),
                                       order_seed, part.n_vertices, original, score)
                    row = {"pair": pair, "method": method, "level": level, **row}
                    rows.append(row)
                    print(f"{part_path.stem} {method:9s} {row['vertices_full']:7d} vertices"
                          f"{f' (order {order_seed})' if orders > 1 else ''}: total {row['total_s']:.2f} s, "
                          f"descriptors {row.get('descriptors_s', 0):.2f} s, solver+refine "
                          f"{row.get('solver_s', 0) + row.get('refine_s', 0):.2f} s, map {row.get('map_s', 0):.2f} s, "
                          f"error {row['error_x100']:.2f} (direct {row['error_direct_x100']:.2f})", flush=True)
        for method in methods:
            levels = sorted({r["level"] for r in rows if r["method"] == method and r["pair"] == pair})
            if len(levels) > 1:
                seconds = [statistics.median(r["total_s"] for r in rows if r["method"] == method
                                             and r["pair"] == pair and r["level"] == level)
                           for level in (levels[0], levels[-1])]
                ratio = round(seconds[1] / seconds[0], 2)
                summary.setdefault("total_ratios", {}).setdefault(pair, {})[method] = ratio
                summary.setdefault(f"{method}_total_ratio", ratio)  # the first pair's
    summary["orders"] = orders
    summary["mean_direct_x100_by_level"] = {
        method: {str(level): round(statistics.mean(r["error_direct_x100"] for r in mine), 2)
                 for level in RUNTIME_LEVELS
                 if (mine := [r for r in rows if r["method"] == method and r["level"] == level])}
        for method in methods}
    for method, by_level in summary["mean_direct_x100_by_level"].items():
        print(f"{method}: mean direct error per level (x{', x'.join(str(4 ** int(lv)) for lv in by_level)} "
              f"the vertices, over pairs{' and orders' if orders > 1 else ''}): "
              f"{' / '.join(f'{value:.2f}' for value in by_level.values())}")
    summary["pair"] = summary["pairs"][0] if len(summary["pairs"]) == 1 else ", ".join(summary["pairs"])
    summary["rows"] = rows
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    io.write_json(out_dir / "runtime.json", summary)
    _plot_runtime(rows, methods, out_dir / "runtime.png")
    print(f"wrote {out_dir}/runtime.json, runtime.png")
    return summary


def _runtime_row(part: Mesh, full: Mesh, options: MatchOptions, order_seed: int, scored: int,
                 original: Any, score: Callable) -> dict:
    """One match of :func:`runtime_curve`: ``part`` and ``full`` as given (``order_seed`` 0) or
    reordered with that seed, its error on the first ``scored`` part vertices (the original ones) and
    its stage seconds. ``original``: a cKDTree of the original full vertices; ``score``: the
    pair's barycentric scorer."""
    part_order, full_order = np.arange(part.n_vertices), np.arange(full.n_vertices)
    matched_part, matched_full = part, full
    if order_seed:
        v, f, part_order = reordered(part.vertices, part.faces, order_seed)
        matched_part = Mesh(v, f, name=part.name)
        v, f, full_order = reordered(full.vertices, full.faces, order_seed)
        matched_full = Mesh(v, f, name=full.name)
    result = match_partial(matched_part, matched_full, options)
    match = np.empty(part.n_vertices, dtype=np.int64)
    match[part_order] = full_order[result.map]  # back in the given order
    _, on_original = original.query(full.vertices[match[:scored]])
    direct, forgiven, _ = score(on_original)
    return {"order": order_seed, "vertices_full": full.n_vertices, "vertices_partial": part.n_vertices,
            "error_direct_x100": round(100 * float(np.nanmean(direct)), 2),
            "error_x100": round(100 * float(np.nanmean(forgiven)), 2),
            **{f"{key}_s": round(value, 3) for key, value in result.timings.items()}}


def _plot_runtime(rows: list[dict], methods: list[str], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 4.0), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    pairs = list(dict.fromkeys(r["pair"] for r in rows))
    for pair in pairs:
        for method in methods:  # the matches in the given order: one point per level
            mine = [r for r in rows if r["method"] == method and r["pair"] == pair and r.get("order", 0) == 0]
            name = method if len(pairs) == 1 else f"{pair.split(' ')[0]} {method}"
            ax.plot([r["vertices_full"] for r in mine], [r["total_s"] for r in mine], marker="o",
                    label=f"{name} total")
            ax.plot([r["vertices_full"] for r in mine], [r.get("solver_s", 0) + r.get("refine_s", 0) for r in mine],
                    marker="x", linestyle="--", label=f"{name} solver + refinement")
    ax.set_xlabel("vertices (full shape)")
    ax.set_ylabel("seconds per match")
    ax.set_title("Runtime against vertex count (SHREC'16)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    with io.atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")
