"""experiments.report's episode pages: for each run on the MJX envs, one web page per test task
that plays seed 0's shown evaluation episode (the one the traces draw: zero-shot episode 0,
few-shot the first prompted one) in brax's viewer (`brax.io.html`, three.js), with orbit, pause
and scrub controls. It needs no OpenGL on the machine that writes it: the bodies' poses come
from MuJoCo's forward kinematics of the qpos recorded in the run's episodes.npz. The page
loads three.js and brax's viewer script from public CDNs when opened (experiments.page_screenshot
serves a local copy instead, for a machine offline)."""
from __future__ import annotations

import os
from typing import List, Tuple

import numpy as np

PAGES_DIR = "pages"
# The viewer fills the browser window (a CSS height).
PAGE_HEIGHT = "100vh"


def body_poses(mj_model, qpos: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """World positions [T + 1, nbody - 1, 3] and orientations (w, x, y, z quaternions)
    [T + 1, nbody - 1, 4] of every body but the world's, for each qpos [T + 1, nq]. Poses
    depend on geometry only, which no task of ours changes, so the env's base model serves
    every task."""
    import mujoco
    data = mujoco.MjData(mj_model)
    pos, rot = [], []
    for q in np.asarray(qpos, np.float64):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj_model, data)
        pos.append(data.xpos[1:].copy())
        rot.append(data.xquat[1:].copy())
    return np.stack(pos), np.stack(rot)


def episode_page(mj_model, qpos: np.ndarray) -> str:
    """The HTML of brax's viewer playing qpos [T + 1, nq] of `mj_model`: one viewer frame per
    recorded step."""
    from brax import base
    from brax.io import html, mjcf
    system = mjcf.load_model(mj_model)
    pos, rot = body_poses(mj_model, qpos)
    zeros = np.zeros_like(pos)
    states = [base.State(q=q, qd=np.zeros(mj_model.nv), x=base.Transform(pos=p, rot=r),
                         xd=base.Motion(ang=z, vel=z), contact=None)
              for q, p, r, z in zip(np.asarray(qpos), pos, rot, zeros)]
    return html.render(system, states, height=PAGE_HEIGHT, colab=False)


def write_pages(runs: List[dict], root: str) -> Tuple[List[str], List[str]]:
    """Pages of every MJX run's test tasks under ROOT/pages (paths relative to root), and one
    line per run skipped, saying why."""
    from experiments.task_pictures import shown_mujoco_frames
    from metadt_jax.core.io import write_text
    shown, skipped = shown_mujoco_frames(runs, root, "episode pages")
    written = []
    for run, env, stem, frames in shown:                      # frames [task, T + 1, nq]
        for task_id, qpos in zip(run["test_task_ids"], frames):
            path = os.path.join(root, PAGES_DIR, f"{stem}-task{task_id}.html")
            write_text(path, episode_page(env.mj_model, qpos))
            written.append(os.path.relpath(path, root))
    return written, skipped
