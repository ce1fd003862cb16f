"""Tracking a sequence of scans of one person: every template vertex followed through time.

``scanmatch run sequence_to_template --set inputs.frames='frames/*.ply'
--set inputs.template=T --out DIR`` runs the scan pipeline on each frame in
order, with three differences from a batch of unrelated scans:

- the template is read, its symmetry found and its spectral preparation
  (eigenbasis, descriptors) done once (:func:`prepare_sequence_template`);
- frame t starts from frame t-1 (``sequence.start: warm``): the previous
  map is carried onto the new scan mesh by nearest vertices (the body moves
  a few centimetres between frames) and only the matcher's refinement runs
  from it (:func:`scanmatch.matching.match_from_map`), so left/right and
  limb choices stay those of the frames before; a warm map that moves far
  from the carried one, or that is flagged, is solved cold too and the map
  more consistent with the previous frame kept;
- frames are streamed: only the previous frame's mesh and map are held,
  tracks go to memory-mapped files and the point cache is appended frame by
  frame, so memory does not grow with the sequence's length;
- a frame's reconstruction (clean to remesh) does not depend on the frames
  before it, so with ``sequence.workers`` 2 (the default on two CPUs) a
  second process reconstructs the next frames into their stage caches while
  this one matches and exports the current frame (:class:`ReconstructAhead`).

Outputs in ``DIR``: ``frames/<name>/`` (each frame's scan outputs, as
``scanmatch run`` writes them, ``template_on_scan.npz`` among them),
``tracks.npz``, ``tracks.pc2`` + ``template_tracked.ply`` (Blender: Mesh
Cache modifier), ``tracks.mp4``, ``view.html``, ``contact_sheet.png`` (of the
least sure frame; frames get none each) and ``report.json``.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import re
import resource
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import io
from .config import PipelineConfig
from .errors import InputError, ScanmatchError
from .matching import MatchOptions, PreparedShape, common_unit
from .mesh import Mesh
from .pipeline import (
    STAGES,
    MatchStage,
    OutputLock,
    ScanJob,
    ScanOutputs,
    TemplateContext,
    _run_log,
    _safe_part,
    _stage_match,
    code_version,
    map_confidence,
    resolve_scans,
    run_scan_outputs,
    template_context,
)
from .pointcache import PointCacheWriter
from .template_cache import prepare_template
from .tracking import TemporalConsistency, carry_map, map_gap

log = logging.getLogger("scanmatch.sequence")

_DIGITS = re.compile(r"(\d+)")


def natural_key(path: Path) -> list:
    """Sort key putting ``frame2`` before ``frame10`` (digit runs compare as numbers)."""
    return [int(part) if part.isdigit() else part.casefold() for part in _DIGITS.split(str(path))]


def resolve_frames(spec: str | list[str] | None) -> list[Path]:
    """A sequence's frame files, in order: a glob's matches in natural order; a list or an
    ``@listfile`` in the order given.

    Raises:
        InputError: unset, a glob matching nothing, a missing file, a frame listed twice.
    """
    if spec is None:
        raise InputError("inputs.frames is not set (use --set inputs.frames='frames/*.ply')")
    frames: list[Path] = []
    for item in spec if isinstance(spec, list) else [spec]:
        found = resolve_scans(str(item))
        is_glob = any(ch in str(item) for ch in "*?[") and not Path(str(item)).is_file()
        frames.extend(sorted(found, key=natural_key) if is_glob else found)
    return resolve_scans([str(p) for p in frames])  # every file checked again, duplicates refused


def frame_output_dirs(frames: list[Path], out: Path) -> list[Path]:
    """``out/frames/<file name without extension>`` per frame (``-2``, ``-3`` for names that collide)."""
    dirs, taken = [], set()
    for frame in frames:
        name = _safe_part(frame.name[: -len(frame.suffix)] if frame.suffix else frame.name)
        unique, n = name, 1
        while unique.casefold() in taken:
            n += 1
            unique = f"{name}-{n}"
        taken.add(unique.casefold())
        dirs.append(out / "frames" / unique)
    return dirs


@dataclass
class SequenceTemplate:
    """The template of a sequence, prepared once: read, its symmetry found (``context``) and its
    spectral preparation done (``prepared``: eigenbasis and SHOT field in the common unit)."""

    context: TemplateContext
    prepared: PreparedShape


def sequence_config(config: PipelineConfig) -> PipelineConfig:
    """``config`` with the sequence's own defaults (:data:`~scanmatch.options.SEQUENCE_CLEAN_DEFAULTS`,
    :data:`~scanmatch.options.SEQUENCE_MATCH_DEFAULTS`, :data:`~scanmatch.options.SEQUENCE_EXPORT_DEFAULTS`)
    for the keys of those sections it does not set itself (in its file or with ``--set``)."""
    from .options import SEQUENCE_CLEAN_DEFAULTS, SEQUENCE_EXPORT_DEFAULTS, SEQUENCE_MATCH_DEFAULTS

    update = {}
    for section, defaults in (("clean", SEQUENCE_CLEAN_DEFAULTS), ("match", SEQUENCE_MATCH_DEFAULTS),
                              ("export", SEQUENCE_EXPORT_DEFAULTS)):
        current = getattr(config, section)
        unset = {key: value for key, value in defaults.items() if key not in current.model_fields_set}
        if unset:
            update[section] = current.model_copy(update=unset)
    return config.model_copy(update=update) if update else config


def match_options(config: PipelineConfig) -> MatchOptions:
    """The matcher options of a pipeline configuration (its ``match`` section without the
    pipeline's own keys)."""
    return config.match.matcher_options()


@functools.cache
def _source_digest() -> str:
    """This module's source hash (read once per process)."""
    return hashlib.sha1(Path(__file__).read_bytes()).hexdigest()[:12]


def prepare_sequence_template(config: PipelineConfig, context: TemplateContext | None = None) -> SequenceTemplate:
    """The one place a sequence prepares its template (kept in memory for the whole loop);
    ``context``: the template already read."""
    context = context or template_context(config)
    return SequenceTemplate(context, prepare_template(context.mesh, match_options(config)).shape)


def frame_matcher(template: SequenceTemplate, previous: ScanOutputs | None, resolve_gap: float,
                  audit: bool = False) -> tuple[MatchStage, str]:
    """The match stage of one frame and the key of what it depends on (for the stage cache).

    Without a previous frame: the cold match against the prepared template. With one: the warm
    start from the previous map carried onto this frame's mesh. The frame is also solved cold when
    its warm map moves farther than ``resolve_gap`` from the carried map, is flagged as probably
    wrong, or ``audit`` asks for an independent check. When the cold and warm maps then differ by
    more than ``resolve_gap``, the one with the higher confidence score is kept; a kept cold map
    that departs from the carried one marks the frame ``re_anchored`` (the frames before it
    probably carry a wrong map: :func:`run_sequence` repairs them backwards).
    """
    context = template.context
    template_vertices = context.mesh.vertices
    unit = common_unit(context.mesh)

    def cold(up: dict, params: dict) -> tuple[dict, dict]:
        return _stage_match(up, context.mesh, context.symmetry, params, template.prepared)

    if previous is None:
        return cold, "cold"

    def warm(up: dict, params: dict) -> tuple[dict, dict]:
        carried = carry_map(previous.mesh.vertices, previous.map, up["vertices"])
        arrays, figures = _stage_match(up, context.mesh, context.symmetry, params, template.prepared, carried)
        gap = map_gap(arrays["map"], carried, template_vertices, unit)
        flagged = _flagged(figures)
        figures["carried_gap"] = round(gap, 5)
        if not (gap > resolve_gap or flagged or audit):
            return arrays, figures
        cold_arrays, cold_figures = cold(up, params)
        apart = map_gap(arrays["map"], cold_arrays["map"], template_vertices, unit)
        keep_cold = apart > resolve_gap and _score(cold_figures) > _score(figures)
        cold_gap = map_gap(cold_arrays["map"], carried, template_vertices, unit)
        resolved = {"why": "audit" if audit and not (gap > resolve_gap or flagged) else
                    "flagged" if flagged else "moved from the carried map",
                    "warm_cold_gap": round(apart, 5), "warm_score": _score(figures), "cold_score": _score(cold_figures),
                    "kept": "cold" if keep_cold else "warm"}
        log.info("frame solved cold too: %s", resolved)
        if not keep_cold:
            return arrays, {**figures, "re_solved": resolved}
        return cold_arrays, {**cold_figures, "carried_gap": round(cold_gap, 5), "re_solved": resolved,
                             "re_anchored": cold_gap > resolve_gap}

    digest = hashlib.sha1(previous.mesh.vertices.tobytes() + previous.map.tobytes()).hexdigest()
    # The warm logic lives here, outside the match stage's hashed code: its own source joins the key.
    return warm, f"warm:{resolve_gap}:{audit}:{digest}:{_source_digest()}"


#: The stages of a frame that do not depend on the frames before it (reconstructed ahead).
RECONSTRUCTION_STAGES = ("load", "clean", "normals", "reconstruct", "remesh")
#: Frames reconstructed ahead of the one being matched: the second process is not left idle while this
#: one solves an audited frame cold too, and one of them is still waiting to start (not yet handed to
#: the second process, which holds two) when this process would wait: it then takes that one itself.
FRAMES_AHEAD = 3


class _ReconstructionDone(Exception):
    """Raised in place of the match of :func:`reconstruct_frame`: the stages before it are stored."""


def _stop_before_match(up: dict, params: dict) -> tuple[dict, dict]:
    raise _ReconstructionDone


def reconstruct_frame(job: ScanJob, context: TemplateContext) -> float:
    """The stages before the match of one frame, computed into the frame's stage cache (the run that
    then processes the frame loads them instead); returns the CPU seconds it took."""
    from threadpoolctl import threadpool_limits

    cpu0 = time.process_time()
    with threadpool_limits(limits=1, user_api="blas"):
        try:
            run_scan_outputs(job, None, context, _stop_before_match, "reconstruct-ahead")
        except _ReconstructionDone:
            pass
    return time.process_time() - cpu0


def reconstruct_ahead_wanted(workers: int) -> bool:
    """Whether ``sequence.workers`` (2 yes, 1 no, 0 when this process may use two CPUs and is not
    itself a batch worker) asks for the second process."""
    from .parallel import in_worker_process, usable_cpu_count

    if workers:
        return workers >= 2
    return not in_worker_process() and usable_cpu_count() >= 2


class ReconstructAhead:
    """Frames reconstructed in a second process, :data:`FRAMES_AHEAD` ahead of the one being processed.

    The process is spawned (not forked: Open3D's and BLAS's thread pools do not survive a fork) once
    per run. When reconstructing is the slower half (this process would wait for the frame it needs),
    this process reconstructs the last queued frame the second one has not started: the two then
    share the reconstructions as well. A frame whose reconstruction failed is left to the run, which
    computes it again and reports the error as for any frame.
    """

    def __init__(self, jobs: list[ScanJob], context: TemplateContext) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.jobs, self.context = jobs, context
        self.pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
        self.futures: dict = {}
        self.taken: set[int] = set()  # frames this process reconstructed ahead

    def _submit_through(self, t: int) -> None:
        for s in range(min(t, len(self.jobs) - 1) + 1):
            if s not in self.futures:
                self.futures[s] = self.pool.submit(reconstruct_frame, self.jobs[s], self.context)

    def start(self) -> None:
        """Queue the first frames (before the template is prepared here: both then run at once)."""
        self._submit_through(FRAMES_AHEAD - 1)

    def wait(self, t: int) -> tuple[bool, float]:
        """Frame t's reconstruction finished (and the next ones queued): (done there, its CPU seconds)."""
        self._submit_through(t + FRAMES_AHEAD)
        future = self.futures.get(t)
        if future is None:
            return False, 0.0
        if not future.done():
            self._take_queued(after=t)
        try:
            return True, round(float(future.result()), 3)
        except Exception as exc:  # noqa: BLE001 - this frame's own run gives the error its place
            log.info("frame %s: reconstruction ahead failed (%s); computed in the run", self.jobs[t].scan, exc)
            return False, 0.0

    def _take_queued(self, after: int) -> None:
        """Reconstruct here the last frame after ``after`` still queued for the second process."""
        from concurrent.futures import Future

        for s in sorted(self.futures, reverse=True):
            if s > after and self.futures[s].cancel():  # cancel fails once the second process holds it
                done: Future = Future()
                try:
                    done.set_result(reconstruct_frame(self.jobs[s], self.context))
                except ScanmatchError as exc:
                    done.set_exception(exc)
                self.futures[s] = done
                self.taken.add(s)
                return

    def close(self) -> None:
        for future in self.futures.values():
            future.cancel()
        self.pool.shutdown(wait=True, cancel_futures=True)


def _frame_force(force: set[str], reconstructed: bool) -> set[str]:
    """The stages a frame recomputes: after its reconstruction ahead (which honoured ``force``), only
    the match when an earlier stage was forced (forcing a stage forces those after it)."""
    if not reconstructed:
        return force
    rest = force - set(RECONSTRUCTION_STAGES)
    return rest | {"match"} if force & set(RECONSTRUCTION_STAGES) else rest


def _score(match_figures: dict) -> float:
    """A match's confidence score (0 when it was not assessed)."""
    return float(match_figures.get("confidence", {}).get("score", 0.0))


def _flagged(match_figures: dict) -> bool:
    return bool(match_figures.get("confidence", {}).get("flagged", False))


def export_frame(frame_dir: Path, scan: ScanOutputs, template: Mesh, config: PipelineConfig) -> dict:
    """The per-frame export hook: called once per finished frame, after the frame's scan outputs
    (``mesh.ply``, the maps, ``template_on_scan.npz``, ``report.json``) are in ``frame_dir``.

    The scan export already wrote the frame's textured mesh (``mesh_textured.obj``) and coloured
    PLYs; extra per-frame files go here, and the returned figures join the
    frame's row of the sequence report. The default adds nothing.
    """
    return {}


#: Runs after each finished frame: (frame folder, its outputs, the template, the configuration) -> figures.
FrameExport = Callable[[Path, ScanOutputs, Mesh, PipelineConfig], dict]


class TrackWriter:
    """The sequence's tracks, written frame by frame (nothing grows in memory with the length).

    Positions, visibility and confidence go to memory-mapped ``.npy`` files in ``out/.tracks``
    and become ``tracks.npz`` when the writer closes; the point cache is appended as frames come.
    """

    def __init__(self, out: Path, names: list[str], template: Mesh, point_cache: bool) -> None:
        from numpy.lib.format import open_memmap

        self.out, self.names, self.template = out, names, template
        self.scratch = out / ".tracks"
        self.scratch.mkdir(parents=True, exist_ok=True)
        shape = (len(names), template.n_vertices)
        self.positions = open_memmap(self.scratch / "positions.npy", "w+", np.float32, (*shape, 3))
        self.visible = open_memmap(self.scratch / "visible.npy", "w+", np.bool_, shape)
        self.confidence = open_memmap(self.scratch / "confidence.npy", "w+", np.float32, shape)
        self.cache = PointCacheWriter(out / "tracks.pc2", template.n_vertices) if point_cache else None
        if point_cache:
            io.write_mesh(out / "template_tracked.ply", template)

    def put(self, t: int, positions: np.ndarray, visible: np.ndarray, confidence: np.ndarray) -> None:
        """Frame t's (V, 3) positions, (V,) visible mask and (V,) confidence (again, for a repaired frame)."""
        self.positions[t], self.visible[t], self.confidence[t] = positions, visible, confidence
        if self.cache:
            if t < self.cache.samples:
                self.cache.rewrite(t, positions)
            else:
                self.cache.write(positions)

    def consistency(self, unit: float) -> tuple[list[dict], dict]:
        """The frame-to-frame figures of the finished tracks (:class:`TemporalConsistency`), read
        frame by frame: per frame, and over the sequence."""
        figures = TemporalConsistency(unit)
        per_frame = [figures.add(self.positions[t], self.visible[t]) for t in range(len(self.names))]
        return per_frame, figures.report()

    def close(self) -> None:
        """Write ``tracks.npz`` (and finish ``tracks.pc2``), then drop the scratch files."""
        for array in (self.positions, self.visible, self.confidence):
            array.flush()
        io.write_npz(self.out / "tracks.npz", {
            "positions": self.positions, "visible": self.visible, "confidence": self.confidence,
            "frames": np.array(self.names), "faces": self.template.faces.astype(np.int64)})
        if self.cache:
            self.cache.close()
        del self.positions, self.visible, self.confidence
        shutil.rmtree(self.scratch, ignore_errors=True)

    def abort(self) -> None:
        if self.cache:
            self.cache.abort()


def peak_memory_mb() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child, MB (Linux: ru_maxrss in kB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"process": round(own / 1024, 1), "largest_child": round(children / 1024, 1)}


def run_sequence(config: PipelineConfig, out: str | Path, *, force: set[str] | None = None,
                 show_progress: bool = False, frame_export: FrameExport = export_frame) -> dict:
    """Track a template through a sequence of scans (see the module docstring).

    Args:
        config: a sequence pipeline's configuration (``inputs.frames`` set).
        out: output folder.
        force: stages to recompute in every frame.
        show_progress: a progress bar over the frames on stderr.
        frame_export: the per-frame export hook (default :func:`export_frame`).

    Returns:
        The sequence report (also ``out/report.json``). A frame that fails is reported with its
        error; its tracks hold the last good positions, not visible, confidence 0.
    """
    import sys

    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    config = sequence_config(config)
    frames = resolve_frames(config.inputs.frames)
    unknown = (force or set()) - set(STAGES)
    if unknown:
        raise InputError(f"--force {sorted(unknown)[0]!r}: unknown stage (stages: {', '.join(STAGES)})")
    options = config.sequence
    t_run = time.perf_counter()
    with OutputLock(out), _run_log(out), threadpool_limits(limits=1, user_api="blas"):
        t0 = time.perf_counter()
        context = template_context(config)
        dirs = frame_output_dirs(frames, out)
        jobs = [ScanJob(config, frame, target, force or set()) for frame, target in zip(frames, dirs)]
        ahead = ReconstructAhead(jobs, context) if reconstruct_ahead_wanted(options.workers) else None
        if ahead:
            ahead.start()
        template = prepare_sequence_template(config, context)
        prepare_seconds = time.perf_counter() - t0
        mesh = template.context.mesh
        tracks = TrackWriter(out, [d.name for d in dirs], mesh, options.pc2)
        reconstructed: dict[int, float] = {}  # frames reconstructed ahead: the CPU seconds it took there

        def solve(t: int, start: ScanOutputs | None, audit: bool) -> tuple[dict, ScanOutputs]:
            matcher, key = frame_matcher(template, start, options.resolve_gap, audit)
            if ahead and t not in reconstructed:
                done, cpu = ahead.wait(t)
                if done:
                    reconstructed[t] = cpu
            t_frame, cpu0 = time.perf_counter(), time.process_time()
            job = ScanJob(config, frames[t], dirs[t], _frame_force(force or set(), t in reconstructed))
            report, scan = run_scan_outputs(job, None, template.context, matcher, key)
            row = _frame_row(dirs[t].name, report, time.perf_counter() - t_frame)
            row["cpu_seconds"] = round(time.process_time() - cpu0, 3)
            row["reconstructed_ahead_cpu_seconds"] = reconstructed.get(t)
            row["reconstructed_ahead_here"] = bool(ahead and t in ahead.taken)
            row["peak_memory_mb"] = peak_memory_mb()["process"]  # so far: flat when nothing accumulates
            row.update(frame_export(dirs[t], scan, mesh, config))
            tracks.put(t, scan.on_scan.positions, scan.on_scan.visible, scan.on_scan.confidence)
            return row, scan

        rows: list[dict] = []
        previous: ScanOutputs | None = None
        held = mesh.vertices.astype(np.float32)  # a failed frame holds the last good positions
        t_last = time.perf_counter()
        try:
            for t in tqdm(range(len(frames)), desc="sequence", unit="frame", file=sys.stderr,
                          disable=not show_progress):
                start = previous if options.start == "warm" else None
                audit = start is not None and options.audit_every > 0 and (t == 1 or t % options.audit_every == 0)
                try:
                    row, scan = solve(t, start, audit)
                except ScanmatchError as exc:
                    log.error("frame %s failed: %s", frames[t], exc)
                    rows.append({"frame": dirs[t].name, "scan": str(frames[t]), "error": str(exc)})
                    tracks.put(t, held, np.zeros(mesh.n_vertices, bool), np.zeros(mesh.n_vertices, np.float32))
                    t_last = time.perf_counter()
                    continue
                rows.append(row)
                if row.get("re_anchored"):
                    _repair_backwards(t, scan, rows, dirs, solve, template.context.mesh, options.resolve_gap)
                # Wall time from the frame before to this one done (waits and repairs included): throughput.
                row["interval_seconds"] = round(time.perf_counter() - t_last, 3)
                t_last = time.perf_counter()
                held, previous = scan.on_scan.positions, scan
            per_frame, consistency = tracks.consistency(common_unit(mesh))
        except BaseException:
            tracks.abort()
            raise
        finally:
            if ahead:
                ahead.close()
        tracks.close()
        pictures = _sequence_pictures(out, options, rows, dirs, mesh) if any("error" not in row for row in rows) else {}
    for row, figures in zip(rows, per_frame):
        row.update(figures)
    report = _sequence_report(config, out, rows, consistency, prepare_seconds, time.perf_counter() - t_run)
    report["pictures"] = pictures
    io.write_json(out / "report.json", report)
    return report


def _sequence_pictures(out: Path, options, rows: list[dict], dirs: list[Path], template: Mesh) -> dict:
    """``tracks.mp4``, ``view.html`` and ``contact_sheet.png`` of the finished sequence, as ``options``
    asks; their seconds (and the frame the contact sheet shows)."""
    from . import pictures

    figures = {}
    for name, wanted, write in (("video", options.video, pictures.write_tracking_video),
                                ("viewer", options.viewer, pictures.write_viewer)):
        if wanted:
            t0 = time.perf_counter()
            write(out)
            figures[f"{name}_seconds"] = round(time.perf_counter() - t0, 3)
    if options.contact_sheet:
        t0 = time.perf_counter()
        # The least sure frame is the one worth a look first (a frame without a score counts as sure).
        done = [(row, folder) for row, folder in zip(rows, dirs) if "error" not in row]
        _, folder = min(done, key=lambda pair: 1.0 if pair[0].get("confidence_score") is None
                        else pair[0]["confidence_score"])
        run = pictures.read_scan_run(folder, template)
        io.write_png(out / "contact_sheet.png", pictures.sheet_of_run(run, title=f"{out.name}: {folder.name}"))
        figures["contact_sheet_seconds"] = round(time.perf_counter() - t0, 3)
        figures["contact_sheet_frame"] = folder.name
    return figures


def _repair_backwards(t: int, scan: ScanOutputs, rows: list[dict], dirs: list[Path],
                      solve: Callable[[int, ScanOutputs | None, bool], tuple[dict, ScanOutputs]],
                      template: Mesh, resolve_gap: float) -> None:
    """Frame t was re-anchored (its cold map won over the one carried from before): solve the
    frames before it again, warm from their successor, until one agrees with what it had."""
    unit = common_unit(template)
    successor = scan
    for s in range(t - 1, -1, -1):
        if "error" in rows[s]:
            break
        old_map = io.read_map(dirs[s] / "mesh_to_template.map")
        row, successor = solve(s, successor, False)
        moved = map_gap(successor.map, old_map, template.vertices, unit)
        rows[s] = {**row, "repaired_from": dirs[s + 1].name, "repair_gap": round(moved, 5)}
        log.info("frame %s solved again from %s: moved %.4f", dirs[s].name, dirs[s + 1].name, moved)
        if moved <= resolve_gap:
            break


def _frame_row(name: str, report: dict, seconds: float) -> dict:
    """A frame's row of the sequence report, from its scan report."""
    match = report["stages"]["match"]
    confidence = map_confidence(report["stages"]) or {}
    row = {"frame": name, "scan": report["scan"], "seconds": round(seconds, 3),
           "start": match.get("start"), "match_seconds": match.get("seconds"),
           "match_cached": match.get("cached"),
           "carried_gap": match.get("carried_gap"), "re_solved": match.get("re_solved"),
           "re_anchored": bool(match.get("re_anchored", False)),
           "flagged": bool(confidence.get("flagged", False)), "confidence_score": confidence.get("score"),
           "warnings": report.get("warnings", [])}
    row.update({key: value for key, value in report["stages"]["template_on_scan"].items()
                if key not in ("seconds", "cached", "confidence")})
    if "evaluation" in report:
        row["evaluation"] = report["evaluation"]
    return row


def _sequence_report(config: PipelineConfig, out: Path, rows: list[dict], consistency: dict,
                     prepare_seconds: float, seconds: float) -> dict:
    done = [r for r in rows if "error" not in r]
    frame_seconds = [r["seconds"] for r in done]
    later = done[1:]  # frame 0 is solved cold in every run
    intervals = [r["interval_seconds"] for r in later if r.get("interval_seconds") is not None]
    cpu = [r["cpu_seconds"] + (r.get("reconstructed_ahead_cpu_seconds") or 0.0) for r in later]
    return {
        "template": str(config.inputs.template), "version": code_version(), "outputs": str(out),
        "frames": len(rows), "frames_failed": len(rows) - len(done),
        "frames_flagged": sum(r["flagged"] for r in done),
        "frames_re_solved": sum(r.get("re_solved") is not None for r in done),
        "start": config.sequence.start,
        "seconds": round(seconds, 3), "template_prepare_seconds": round(prepare_seconds, 3),
        "median_seconds_per_frame": round(float(np.median(frame_seconds)), 3) if frame_seconds else None,
        # Frames after the first: wall time between finished frames (with a second process reconstructing
        # ahead, the frame's own seconds leave its reconstruction out) and CPU seconds in both processes.
        "median_interval_seconds": round(float(np.median(intervals)), 3) if intervals else None,
        "median_cpu_seconds_per_frame": round(float(np.median(cpu)), 3) if cpu else None,
        "reconstructed_ahead": sum(r.get("reconstructed_ahead_cpu_seconds") is not None for r in done),
        "reconstructed_ahead_here": sum(bool(r.get("reconstructed_ahead_here")) for r in done),
        "frames_repaired": sum("repaired_from" in r for r in rows),
        "temporal_consistency": consistency,
        "peak_memory_mb": peak_memory_mb(),
        "per_frame": rows,
    }
