"""shared.metrics.MetricsWriter and EvalWriter: metrics.csv and eval.csv rows under one header,
also across a resume by a version of the code that writes more columns than the file has."""

from __future__ import annotations

import csv
import math

from shared.metrics import EVAL_COLUMNS, EvalRecord, EvalWriter, MetricsWriter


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


def _record(step: int, prior: list[float] | None) -> EvalRecord:
    return EvalRecord.of([1.0, 3.0], weights_version=step, learner_step=step, env_steps=10.0 * step,
                         wall_s=1.0, eval_s=0.5, prior_returns=prior)


def test_eval_rows_carry_the_no_search_return_and_read_back(tmp_path):
    w = EvalWriter(tmp_path)
    w.write(_record(1, [4.0, 8.0]))
    w.write(_record(2, None))  # eval.prior_episodes=0: the column left empty
    w.close()
    rows = list(csv.DictReader(open(tmp_path / "eval.csv", newline="")))
    assert list(rows[0]) == EVAL_COLUMNS and rows[1]["prior_return_mean"] == ""
    back = [EvalRecord.from_row(r) for r in rows]
    assert back[0].prior_return_mean == 6.0 and back[0].return_mean == 2.0
    assert math.isnan(back[1].prior_return_mean)
    assert back[0].tensorboard_row()["eval/prior_return_mean"] == 6.0
    assert "eval/prior_return_mean" not in back[1].tensorboard_row()


def test_resumed_eval_writer_appends_under_an_older_header(tmp_path):
    old = [c for c in EVAL_COLUMNS if c != "prior_return_mean"]  # eval.csv before the column
    (tmp_path / "eval.csv").write_text(",".join(old) + "\n1,100,50,3,5,1,4,10,1,0\n")
    w = EvalWriter(tmp_path)
    w.write(_record(2, [4.0]))
    w.close()
    rows = list(csv.reader(open(tmp_path / "eval.csv", newline="")))
    assert rows[0] == old and all(len(r) == len(old) for r in rows)
    back = [EvalRecord.from_row(r) for r in csv.DictReader(open(tmp_path / "eval.csv"))]
    assert [b.learner_step for b in back] == [100, 2] and all(
        math.isnan(b.prior_return_mean) for b in back)
