"""experiments.bench_seed_processes: two one-seed processes of the smoke model started together
(the row's rate is every timed step over the span from the first start to the last end), and
the CLI's order of layouts, rows and table with the processes stubbed."""
import json

import pytest

import experiments.bench_seed_processes as bench
from experiments.bench_seed_processes import main, run_processes, summary_line


def test_processes_are_timed_together():
    row = run_processes(2, 1, 3, "float32", "smoke")
    assert (row["processes"], row["seeds_per_process"], row["seeds"]) == (2, 1, 2)
    assert row["device"].startswith("cpu") and len(row["first_call_s_each"]) == 2
    # 2 seeds x 3 steps over the span; each process's own window lies inside the span.
    assert abs(row["seed_steps_per_s"] - 6 / row["span_s"]) < 1e-9
    assert len(row["steps_per_s_each"]) == 2
    assert all(x >= 3 / row["span_s"] * (1 - 1e-9) for x in row["steps_per_s_each"])


def test_one_program_then_one_process_per_seed(tmp_path, capsys, monkeypatch):
    calls = []

    def fake(n_processes, seeds_each, steps, dtype, preset):
        calls.append((n_processes, seeds_each, steps, dtype, preset))
        return {"processes": n_processes, "seeds_per_process": seeds_each,
                "seed_steps_per_s": 100.0 * n_processes, "steps_per_s_each": [50.0] * n_processes,
                "device": "gpu:test"}

    monkeypatch.setattr(bench, "run_processes", fake)
    out = tmp_path / "rows.jsonl"
    assert main(["--seeds", "5", "--steps", "7", "--out", str(out)]) == 0
    assert calls == [(1, 5, 7, "bfloat16", "paper"), (5, 1, 7, "bfloat16", "paper")]
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["processes"], r["seeds_per_process"]) for r in rows] == [(1, 5), (5, 1)]
    printed = capsys.readouterr().out
    assert "| 5 x 1 | 500 | 50, 50, 50, 50, 50 | gpu:test |" in printed
    assert all(summary_line(r) in printed for r in rows)


def test_a_failed_process_is_one_error_line(capsys, monkeypatch):
    def failing(*args):
        raise RuntimeError("bench process(es) [1] failed")

    monkeypatch.setattr(bench, "run_processes", failing)
    assert main(["--steps", "2"]) == 1
    assert capsys.readouterr().err.strip() == "error: bench process(es) [1] failed"


def test_bad_arguments_are_one_error_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--seeds", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--seeds" in err[-1] and "0" in err[-1]
