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


def test_a_cold_subset_is_compared_with_warm_on_its_frames(tmp_path):
    report = _run(tmp_path, [9.0, 2.0, 4.0, 6.0], [1.0, 1.0, 1.0, 1.0])
    rows = [{"frame": r["frame"], "warm_error_x100": float(t), "warm_misplaced_fraction": 0.0, "warm_precision": 1.0,
             "warm_recall": 0.9, "warm_match_seconds": 1.0} for t, r in enumerate(report["per_frame"])]
    for t in (0, 2):  # the cold run solved every second frame
        rows[t].update({"cold_error_x100": 10.0 + t, "cold_misplaced_fraction": 0.5 * t, "cold_precision": 1.0,
                        "cold_recall": 0.8, "cold_match_seconds": 3.0})
    cold_report = {**report, "per_frame": [report["per_frame"][0], report["per_frame"][2]]}
    runs = {"warm": {"report": report, "wall": 21.0, "cpu": 12.0, "stage_cpu": {}},
            "cold": {"report": cold_report, "wall": 10.0, "cpu": 6.0, "stage_cpu": {}}}
    summary = _summary(rows, runs, [], [], False)
    assert summary["warm_on_cold_frames"] == {"frames": 2, "mean_error_x100": 1.0, "visible_recall": 0.9}
    assert summary["cold"]["frames"] == 2 and summary["cold"]["mean_error_x100"] == 11.0
    assert summary["cold"]["misplaced_frames"] == 1 and summary["cold"]["worst_frame_error_x100"] == 12.0
    assert summary["warm"]["frames"] == 4 and summary["warm"]["mean_error_x100"] == 1.5
