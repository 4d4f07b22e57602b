"""experiments.report's per-task pictures of smoke-preset runs of Point-Robot and Cheetah-Vel:
each PNG is valid, of the size its JSON states, not blank, and draws exactly what the run's
results.json records (per-task returns, reference returns, episode traces); and Cheetah-Vel's
episode pages (brax's viewer) hold the shown episode's every frame and the model's bodies."""
import base64
import json
import os
import re
import shutil
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

import envs
from experiments.episode_pages import body_poses
from experiments.page_screenshot import local_page
from experiments.report import build_report, main
from metadt_jax.algos.common import SCORES
from metadt_jax.configs import resolve
from metadt_jax.pipeline import EPISODES_FILE, run
from synthetic_data import write_synthetic_datasets


@pytest.fixture(scope="module")
def cheetah_run(tmp_path_factory):
    """A Cheetah-Vel smoke-preset run, one seed, few-shot, on data made here (the Point-Robot
    run has two: on CPU each seed is its own copy of the training step, compiled again)."""
    root = tmp_path_factory.mktemp("cheetah")
    cfg = resolve("cheetah_vel", "smoke", mode="few_shot", num_seeds=1)
    env = envs.make("cheetah_vel")
    write_synthetic_datasets(cfg, env, str(root / "cache"))
    results = run(cfg, str(root / "run"), cache=str(root / "cache"), progress=False)
    return str(root / "run"), results


@pytest.fixture(scope="module")
def point_robot_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("point")
    cfg = resolve("point_robot", "smoke", num_seeds=2)
    write_synthetic_datasets(cfg, envs.make("point_robot"), str(root / "cache"), seed=1)
    results = run(cfg, str(root / "run"), cache=str(root / "cache"), progress=False)
    return str(root / "run"), results


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def _check_pictures(run_dir, results, series):
    report = build_report(run_dir)
    stem = os.path.join(run_dir, "tasks", f"{results['env']}-medium-meta_dt-{results['mode']}")
    drawn = {}
    for kind in ("returns", "traces"):
        png, meta = f"{stem}-{kind}.png", f"{stem}-{kind}.json"
        assert os.path.relpath(png, run_dir) in report
        drawn[kind] = json.load(open(meta))
        assert _png_size(png) == (drawn[kind]["width"], drawn[kind]["height"])
        assert Image.open(png).mode == "P"                          # a 256-colour palette
        pixels = np.asarray(Image.open(png).convert("RGB"))
        assert pixels.shape == (drawn[kind]["height"], drawn[kind]["width"], 3)
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10   # not blank
    record = results["test_tasks"]
    returns = drawn["returns"]
    assert returns["task_ids"] == results["test_task_ids"]
    assert returns["per_task"] == results["test_return_per_task"]
    per_seed = np.asarray(SCORES[results["mode"]](np.asarray(results["test_episode_returns"])))
    np.testing.assert_allclose(returns["per_seed"], per_seed)
    np.testing.assert_allclose(np.mean(returns["per_seed"], 0), results["test_return_per_task"],
                               rtol=1e-6)
    for key in ("data_return", "expert_return", "random_return"):
        assert returns[key] == record[key] and len(record[key]) == len(results["test_task_ids"])
    traces = drawn["traces"]
    assert list(traces["agent"]) == series
    for key in ("agent", "agent_reward", "targets", "data", "expert", "episode"):
        assert traces[key] == record["traces"][key]
    # The traced episodes are those evaluated: seed s, task i, episode `episode`.
    with np.load(os.path.join(run_dir, EPISODES_FILE)) as f:
        rewards = f["rewards"]                                    # [S, task, T]
    episode = results["test_episode_returns"]
    np.testing.assert_allclose(rewards.sum(-1), np.asarray(episode)[:, :, traces["episode"]],
                               rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(traces["agent_reward"], rewards, rtol=1e-4, atol=1e-5)
    return drawn


def test_point_robot_pictures(point_robot_run, tmp_path):
    run_dir, results = point_robot_run
    drawn = _check_pictures(run_dir, results, ["position"])
    assert drawn["traces"]["episode"] == 0                          # zero-shot: episode 0
    # Meta-DT's G* at every step of the shown episodes: one training-task figure here.
    np.testing.assert_allclose(results["test_tasks"]["traces"]["agent_target_return"],
                               np.full((2, 5, 20), results["target_return"]), rtol=1e-4)
    paths = np.asarray(drawn["traces"]["agent"]["position"])      # [S, task, T + 1, 2]
    assert paths.shape == (2, 5, 21, 2) and np.all(paths[:, :, 0] == 0)   # from the origin
    goals = envs.make("point_robot").task_split().select(results["test_task_ids"])["goal"]
    np.testing.assert_allclose(drawn["traces"]["targets"]["position"], goals)
    # The agent's last step's reward is minus its final distance to the goal.
    final = np.linalg.norm(paths[:, :, -1] - goals, axis=-1)
    np.testing.assert_allclose(np.asarray(drawn["traces"]["agent_reward"])[:, :, -1], -final,
                               rtol=1e-4)   # both rounded to 5 significant digits


def test_cheetah_vel_pictures_and_no_video_without_gl(cheetah_run, tmp_path, capsys,
                                                      monkeypatch):
    run_dir, results = cheetah_run
    drawn = _check_pictures(run_dir, results, ["forward velocity"])
    assert drawn["traces"]["episode"] == 1                          # few-shot: first prompted
    targets = envs.make("cheetah_vel").task_split().select(results["test_task_ids"])["velocity"]
    np.testing.assert_allclose(drawn["traces"]["targets"]["forward velocity"], targets)
    # episodes.npz holds qpos per step (frames) for rendering: [S, task, T + 1, nq].
    with np.load(os.path.join(run_dir, EPISODES_FILE)) as f:
        assert f["frames"].shape == (1, 5, 201, 9)
        velocity = np.asarray(drawn["traces"]["agent"]["forward velocity"])
        np.testing.assert_allclose(velocity, f["observations"][..., 8], rtol=1e-4, atol=1e-4)
    # --video without an OpenGL backend: one line, and the report is still written.
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    os.remove(copy / "report.md")
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    assert main([str(copy), "--video"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("[report] videos skipped: no MuJoCo OpenGL "
                                               "backend here (MUJOCO_GL=no-such-backend"), err
    assert os.path.exists(copy / "report.md") and not os.path.exists(copy / "videos")


def _page_system(path):
    """The system JSON a brax viewer page embeds (base64 of zlib-compressed JSON)."""
    page = open(path).read()
    encoded = re.search(r'var system = "([A-Za-z0-9+/=]+)"', page)[1]
    return json.loads(zlib.decompress(base64.b64decode(encoded)))


def test_cheetah_vel_episode_pages(cheetah_run):
    run_dir, results = cheetah_run
    report = build_report(run_dir)
    env = envs.make("cheetah_vel")
    bodies = [env.mj_model.body(i).name for i in range(1, env.mj_model.nbody)]
    with np.load(os.path.join(run_dir, EPISODES_FILE)) as f:
        frames = f["frames"]                                       # [S, task, T + 1, nq]
    for i, task_id in enumerate(results["test_task_ids"]):
        rel = f"pages/cheetah_vel-medium-meta_dt-few_shot-task{task_id}.html"
        assert f"]({rel})" in report
        system = _page_system(os.path.join(run_dir, rel))
        assert system["link_names"] == bodies
        assert set(system["geoms"]) == {"world", *bodies}
        states = system["states"]["x"]
        assert len(states) == frames.shape[2] == env.episode_len + 1   # every frame
        pos, rot = body_poses(env.mj_model, frames[0, i])
        np.testing.assert_allclose([s["pos"] for s in states], pos, atol=1e-6)
        np.testing.assert_allclose([s["rot"] for s in states], rot, atol=1e-6)
        # The torso moves as the recorded root coordinate (qpos[0]: x) does.
        np.testing.assert_allclose(pos[:, 0, 0] - pos[0, 0, 0],
                                   frames[0, i, :, 0] - frames[0, i, 0, 0], atol=1e-5)


def test_page_assets_rewritten_to_local_copies(cheetah_run, tmp_path):
    run_dir, results = cheetah_run
    build_report(run_dir)
    page = open(os.path.join(run_dir, "pages", f"cheetah_vel-medium-meta_dt-few_shot-task"
                             f"{results['test_task_ids'][0]}.html")).read()
    missing = r"es-module-shims@1\.6\.3 is not installed under .*\(npm install es-module-shims"
    with pytest.raises(ValueError, match=missing):
        local_page(page, str(tmp_path))
    for pkg, ver, meta in (("three", "0.150.1", {}), ("lil-gui", "0.18.0",
                                                       {"module": "dist/lil-gui.esm.js"}),
                           ("pako", "2.1.0", {}), ("es-module-shims", "1.6.3", {})):
        os.makedirs(tmp_path / "node_modules" / pkg)
        json.dump({"version": ver, "main": "index.js", **meta},
                  open(tmp_path / "node_modules" / pkg / "package.json", "w"))
    local = local_page(page, str(tmp_path))
    assert "https://" not in local and "http://" not in local
    assert '"lilgui": "/node_modules/lil-gui/dist/lil-gui.esm.js"' in local
    assert '"viewer": "/viewer/viewer.js"' in local
    assert '"three": "/node_modules/three/build/three.module.js"' in local


def test_save_png_keeps_the_drawing_in_a_palette_and_writes_only_its_file(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.task_pictures import save_png

    def figure():
        fig, ax = plt.subplots(figsize=(3, 2))
        for i in range(4):
            ax.plot([0, 1, 2], [i, i + 1, i * 2], label=str(i))
        ax.fill_between([0, 1, 2], [0, 0, 0], [1, 2, 1], alpha=0.2)
        ax.legend()
        return fig

    path = tmp_path / "sub" / "f.png"
    save_png(figure(), str(path), dpi=100)
    assert _png_size(str(path)) == (300, 200)
    drawn = np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)
    reference = figure()
    reference.tight_layout()
    reference.canvas.draw()
    rgb = np.asarray(reference.canvas.buffer_rgba())[..., :3].astype(np.int16)
    plt.close(reference)
    # 256 colours of an anti-aliased line plot: every pixel within 32 levels of the RGBA
    # rendering, more than 95% of them exact.
    error = np.abs(drawn - rgb).max(-1)
    assert error.max() <= 32 and np.mean(error == 0) > 0.95
    assert os.listdir(path.parent) == ["f.png"]
