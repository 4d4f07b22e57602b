"""`experiments.report DIR --video`: a GIF of each test task's shown evaluation episode (seed
0's, from the run's episodes.npz: qpos per step) for runs on the MJX envs, rendered by
MuJoCo's own renderer. It needs an OpenGL backend (MUJOCO_GL=egl on a GPU machine, osmesa
elsewhere); without one, one line says the videos are skipped and the report goes on."""
from __future__ import annotations

import os
import subprocess
import sys
from typing import List, Optional, Tuple

import numpy as np

# Every FRAME_STRIDE-th step is drawn, at this many pixels.
FRAME_STRIDE = 2
HEIGHT, WIDTH = 240, 320


def gl_backend_error() -> Optional[str]:
    """None if MuJoCo can render here with MUJOCO_GL as set, else why not (one line). Tried in
    a child process: a failed GL start prints warnings and leaves a half-made renderer."""
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom "
             "size=\\'.1\\'/></worldbody></mujoco>'); mujoco.Renderer(m, 8, 8).close()")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=120)
    if done.returncode == 0:
        return None
    last = (done.stderr.strip().splitlines() or ["no message"])[-1]
    return (f"no MuJoCo OpenGL backend here (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}: "
            f"{last}); set MUJOCO_GL=egl or osmesa where one is installed")


def episode_gif(env, qpos: np.ndarray, path: str) -> None:
    """Renders qpos [T + 1, nq] of `env`'s model to a GIF at `path`, the camera following the
    root body (needs `gl_backend_error()` None)."""
    import mujoco
    from PIL import Image
    from metadt_jax.core.io import atomic_path
    model = env.mj_model
    renderer = mujoco.Renderer(model, HEIGHT, WIDTH)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid, camera.distance, camera.elevation = 1, 3.5, -15.0
    images = []
    try:
        for q in qpos[::FRAME_STRIDE]:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera)
            images.append(Image.fromarray(renderer.render()))
    finally:
        renderer.close()
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=max(int(1000 * env.dt * FRAME_STRIDE), 20))


def write_videos(runs: List[dict], root: str) -> Tuple[List[str], List[str]]:
    """GIFs of every run's test tasks under ROOT/videos (paths relative to root), and one
    line per run or reason skipped."""
    from experiments.task_pictures import shown_mujoco_frames
    why = gl_backend_error()
    if why is not None:
        return [], [f"videos skipped: {why}"]
    shown, skipped = shown_mujoco_frames(runs, root, "videos")
    written = []
    for run, env, stem, frames in shown:                      # frames [task, T + 1, nq]
        for task_id, qpos in zip(run["test_task_ids"], frames):
            path = os.path.join(root, "videos", f"{stem}-task{task_id}.gif")
            episode_gif(env, qpos, path)
            written.append(os.path.relpath(path, root))
    return written, skipped
