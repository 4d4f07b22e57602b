"""The README's API example runs as written (in a temporary folder)."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_python_example_runs(tmp_path, monkeypatch):
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)
    assert int(scope["start"]) == 4
    assert len(scope["results"]["test_return_per_seed"]) == 2
    assert scope["returns"].shape[:2] == (2, 5)           # [seed, test task, episode]
    assert os.path.exists(tmp_path / "runs" / "api-demo" / "results.json")


def test_readme_has_exactly_two_setup_commands():
    text = open(os.path.join(ROOT, "README.md")).read()
    setup = text[text.index("## Set up"):text.index("## CLI")]
    commands = re.findall(r"```bash\n(.*?)```", setup, re.S)
    assert len(commands) == 2
    assert "experiments.run" in commands[0] and "pytest" in commands[1]
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert commands[1].strip() in ci
