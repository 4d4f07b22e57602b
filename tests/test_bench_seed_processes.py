"""experiments.bench_seed_processes on the smoke model: one program of two seeds, then two
processes of one seed each, started together; the row's rate is every timed step over the
span from the first start to the last end."""
import json

import pytest

from experiments.bench_seed_processes import main, summary_line


def test_one_program_then_one_process_per_seed(tmp_path, capsys):
    out = tmp_path / "rows.jsonl"
    assert main(["--seeds", "2", "--steps", "3", "--preset", "smoke", "--dtype", "float32",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["processes"], r["seeds_per_process"]) for r in rows] == [(1, 2), (2, 1)]
    for r in rows:
        assert r["seeds"] == 2 and r["steps"] == 3 and r["device"].startswith("cpu")
        assert len(r["steps_per_s_each"]) == r["processes"] == len(r["first_call_s_each"])
        # 2 seeds x 3 steps over the span; each process's own window is inside the span.
        assert abs(r["seed_steps_per_s"] - 6 / r["span_s"]) < 1e-9
        assert all(x >= 3 / r["span_s"] * (1 - 1e-9) for x in r["steps_per_s_each"])
        assert summary_line(r) in printed


def test_bad_arguments_are_one_error_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--seeds", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--seeds" in err[-1] and "0" in err[-1]
