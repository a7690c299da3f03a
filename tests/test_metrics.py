"""shared.metrics.MetricsWriter: metrics.csv rows under one header, also across a resume by a
version of the code that writes more columns than the file has."""

from __future__ import annotations

import csv

from shared.metrics import MetricsWriter


def test_resumed_writer_keeps_the_files_header_so_rows_stay_aligned(tmp_path):
    w = MetricsWriter(tmp_path, columns=["wall_s", "learner/step"])
    w.write({"wall_s": 1.5, "learner/step": 10})
    w.close()
    # a later writer (a resumed run) knows one more column: the file keeps its two
    w = MetricsWriter(tmp_path, columns=["wall_s", "learner/step", "learner/policy_entropy"])
    w.write({"wall_s": 2.5, "learner/step": 20, "learner/policy_entropy": 3.0})
    w.close()
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows == [["wall_s", "learner/step"], ["1.5", "10"], ["2.5", "20"]]


def test_new_file_gets_the_writers_columns(tmp_path):
    w = MetricsWriter(tmp_path, columns=["a", "b"])
    w.write({"b": 2, "a": 1, "extra": 9})
    w.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["a,b", "1,2"]
