"""metadt_jax.core.progress: a stage's CSV log holds each step once, also after a resume."""
import csv

from metadt_jax.core.progress import Progress


def _steps(path):
    with open(path, newline="") as f:
        header, *rows = list(csv.reader(f))
    assert header == ["steps", "seconds", "loss"]
    return [int(r[0]) for r in rows], [float(r[2]) for r in rows]


def test_a_resumed_stage_logs_each_step_once(tmp_path):
    path = tmp_path / "meta_dt.csv"
    first = Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path))
    for step in (1, 2, 3, 4):
        first.update(step, loss=float(step))
    # Killed after step 4, its state saved at step 2: the resumed run logs 3, 4, 5 again.
    resumed = Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path), resumed_at=2)
    assert _steps(path) == ([1, 2], [1.0, 2.0])
    for step in (3, 4, 5):
        resumed.update(step, loss=10.0 * step)
    assert _steps(path) == ([1, 2, 3, 4, 5], [1.0, 2.0, 30.0, 40.0, 50.0])
    # A run that starts the stage from step 0 (no saved state) starts the log over.
    Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path)).update(1, loss=7.0)
    assert _steps(path) == ([1], [7.0])
    # A stage that resumes where its log ends leaves the log as it is.
    Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path), resumed_at=1)
    assert _steps(path) == ([1], [7.0])


def test_a_row_cut_short_by_a_kill_is_dropped_on_resume(tmp_path):
    path = tmp_path / "meta_dt.csv"
    first = Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path))
    for step in (1, 2):
        first.update(step, loss=float(step))
    # Killed while writing a row, its state saved at step 2: the row's start "1,0.0" (of a
    # longer step number) has no newline, and its step alone (1 <= 2) would keep it.
    with open(path, "a") as f:
        f.write("1,0.0")
    Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path), resumed_at=2)
    assert _steps(path) == ([1, 2], [1.0, 2.0])
    # A header cut short leaves no log at all.
    path.write_text("steps,sec")
    Progress("meta_dt", 5, enabled=False, log_dir=str(tmp_path), resumed_at=2)
    assert not path.exists()
