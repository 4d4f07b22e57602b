"""experiments.sweep: cells run once, a rerun skips finished cells, bad input fails first."""
import json
import os

from experiments.sweep import main

ARGS = ["--envs", "point_robot", "--algos", "dt,wo_prompt", "--modes", "zero_shot",
        "--preset", "smoke", "--quiet"]


def test_sweep_runs_cells_and_resumes(tmp_path, capsys):
    out, cache = str(tmp_path / "sweep"), str(tmp_path / "cache")
    argv = ARGS + ["--out", out, "--cache", cache]
    assert main(argv) == 0
    cells = [os.path.join(out, "point_robot", "medium", algo, "zero_shot", "results.json")
             for algo in ("dt", "wo_prompt")]
    assert all(os.path.exists(c) for c in cells)
    index = json.load(open(os.path.join(out, "sweep.json")))
    assert [c["state"] for c in index["cells"]] == ["ran", "ran"]
    first = open(cells[0]).read()
    mtime = os.path.getmtime(cells[0])
    # An interrupted sweep: the second cell's results are gone; the rerun redoes only it.
    os.remove(cells[1])
    capsys.readouterr()
    assert main(argv) == 0
    log = capsys.readouterr().out
    assert "point_robot medium dt zero_shot: finished earlier, not rerun" in log
    assert "point_robot medium wo_prompt zero_shot: test return" in log
    assert os.path.getmtime(cells[0]) == mtime and open(cells[0]).read() == first
    assert os.path.exists(cells[1])
    # A cell whose config changed is not "finished": --set changes every cell.
    assert main(argv + ["--set", "eval.zero_shot_episodes=1"]) == 0
    assert json.load(open(cells[0]))["config"]["eval"]["zero_shot_episodes"] == 1


def test_bad_cell_fails_before_any_run(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["--envs", "point_robot", "--algos", "dt,bogus", "--out", str(out),
                 "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown algo 'bogus'" in err[0]
    assert not out.exists()
    assert main(["--envs", "point_robot", "--study", "depth", "--out", str(out)]) == 2
    assert "unknown study 'depth'" in capsys.readouterr().err
