"""The typed stage results of mvba.results: JSON round trips and the CLI summaries they print.
(ReconstructionCounts / Timing / BatchComparison on a real run: tests/test_reconstruct.py.)"""
from __future__ import annotations

import json

from mvba.results import CeresBatchSummary, TrackSummary

SUMMARY = {"frame_sets": 40, "seconds": 4.676, "frame_sets_per_second": 8.55,
           "track_ids_allocated": 1512, "frames_missing": [0, 0, 1, 0],
           "frames_dark": [0, 0, 0, 0], "time_gaps": 2, "tracks": 1402, "observations": 30303}


def test_track_summary_from_track_report_and_its_cli_text(tmp_path):
    """`TrackSummary.load(tracks.npz)` reads track_report.json beside it (only the named
    fields; the report holds more) and prints the counts, the gaps and the time gaps."""
    (tmp_path / "track_report.json").write_text(json.dumps({"summary": SUMMARY}))
    s = TrackSummary.load(tmp_path / "tracks.npz")
    assert (s.frame_sets, s.observations, s.tracks, s.time_gaps) == (40, 30303, 1402, 2)
    assert set(s.to_dict()) < set(SUMMARY) and TrackSummary.from_dict(s.to_dict()) == s
    lines = str(s).splitlines()
    assert lines[0] == "30303 observations of 1402 tracks in 40 frame sets (8.55 frame sets/s)"
    assert lines[1].startswith("gaps: missing [0, 0, 1, 0], dark [0, 0, 0, 0]")
    assert lines[2].startswith("time gaps: 2 ")
    quiet = TrackSummary.from_dict({**SUMMARY, "frames_missing": [0] * 4, "time_gaps": 0})
    assert len(str(quiet).splitlines()) == 1


def test_ceres_batch_summary_reads_a_comparison_entry():
    """comparison.json's "ceres_batch" entry (status + the summary's fields) back into the
    dataclass; its text names the cost, the iterations and the observations left out."""
    fields = list(CeresBatchSummary.__dataclass_fields__)
    entry = {"status": "ok", **{k: None for k in fields}}
    entry.update(final_cost=42792.84997, iterations=8, termination="CONVERGENCE",
                 handover={"observations_left_out_total": {"behind": 3, "wide": 0},
                           "observations_used_total": 1000, "max_ray_angle_deg": 88.0},
                 self_calibration={"status": "ok", "parameters": [], "held": []})
    s = CeresBatchSummary.from_dict(entry)
    assert list(s.to_dict()) == fields and s.to_dict()["final_cost"] == 42792.84997
    text = str(s)
    assert text.startswith("ceres batch: final cost 42792.8 (Ceres, 8 iterations, CONVERGENCE)")
    assert "left out 3: behind 3" in text
    assert text.splitlines()[-1].startswith("self-calibration: no calibration prior")
