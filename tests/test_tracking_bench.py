"""The tracking bench's speed figures, on made-up run reports (the bench itself needs the crane data)."""

import json

from scanmatch.tracking_bench import _stage_cpu_seconds, _summary


def _run(tmp_path, intervals, cpu):
    rows = []
    for t, (interval, seconds) in enumerate(zip(intervals, cpu)):
        name = f"f{t}"
        folder = tmp_path / "frames" / name
        folder.mkdir(parents=True)
        stages = {"clean": {"computed_cpu_seconds": seconds, "cached": True},
                  "normals": {"used": False}, "export": {"cpu_seconds": 1.0}}
        (folder / "report.json").write_text(json.dumps({"stages": stages}))
        rows.append({"frame": name, "seconds": interval / 2, "interval_seconds": interval, "match_seconds": 1.0})
    report = {"per_frame": rows, "frames_re_solved": 0, "frames_flagged": 0, "temporal_consistency": {},
              "peak_memory_mb": {}, "reconstructed_ahead": len(rows), "median_cpu_seconds_per_frame": 3.0}
    return report


def test_stage_cpu_is_the_median_over_the_frames_after_the_first(tmp_path):
    report = _run(tmp_path, [9.0, 2.0, 4.0, 6.0], [100.0, 1.0, 2.0, 3.0])
    assert _stage_cpu_seconds(tmp_path, report) == {"clean": 2.0, "export": 1.0}


def test_throughput_uses_the_interval_between_frames(tmp_path):
    report = _run(tmp_path, [9.0, 2.0, 4.0, 6.0], [1.0, 1.0, 1.0, 1.0])
    rows = [{"frame": r["frame"], "warm_error_x100": 1.0, "warm_misplaced_fraction": 0.0, "warm_precision": 1.0,
             "warm_recall": 1.0, "warm_match_seconds": 1.0} for r in report["per_frame"]]
    runs = {"warm": {"report": report, "wall": 21.0, "cpu": 12.0, "stage_cpu": {}}}
    summary = _summary(rows, runs, [16.0, 8.0], [20.0, 18.0], False)
    # Frames 1-3: the intervals 2, 4, 6 (not the frames' own seconds, which leave the reconstruction out).
    assert summary["warm"]["median_seconds_per_frame"] == 4.0
    assert summary["independent"]["warm_throughput_ratio"] == 3.0
    assert summary["independent"]["median_cpu_seconds_per_frame"] == 19.0
    assert summary["warm"]["median_cpu_seconds_per_frame"] == 3.0
