"""Does the world model's z name the task? The trained world models of a Meta-DT run (every
seed), probed on the training tasks' data they were trained on (paper Sec. 4.1: z_t =
E_psi(mu_t), the reward decoder R_phi(s_t, a_t, s_t+1, z_t)).

    python -m experiments.context_probe --env cheetah_dir --cache CACHE [--preset paper]
                                        [--num-seeds 5] [--set STAGE.FIELD=VALUE ...]

The run (env, preset, seeds and --set values) must have been trained in CACHE. Prints one JSON
line per seed, over the steps t >= h (whose context holds no padding):
- z_task_accuracy: the share of steps whose z_t is nearest (squared distance) its own task's
  mean z (chance: 1 / the number of training tasks);
- reward_rmse_own_z: the reward decoder's error (raw units) with each step's own z_t;
- reward_rmse_swapped_z: its error with z_t replaced by the next training task's mean z
  (task i -> i + 1 mod n). A decoder that reads the task from z then predicts the other
  task's reward and errs by about the gap between the two; one that ignores z errs as with
  its own z;
- reward_rms: the data's reward RMS, for scale.
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli_types import add_trained_run_arguments


def task_mean_latents(z: np.ndarray, h: int) -> np.ndarray:
    """z [task, episode, T, latent] -> each task's mean z over its steps t >= h [task, latent]."""
    return z[:, :, h:].mean((1, 2))


def nearest_task_accuracy(z: np.ndarray, means: np.ndarray) -> float:
    """z [task, ..., latent] (axis 0 the task the step came from), means [task, latent] -> the
    share of steps whose nearest mean (squared distance) is their own task's."""
    dist = np.square(z[..., None, :] - means).sum(-1)               # [task, ..., task]
    own = np.arange(z.shape[0]).reshape((-1,) + (1,) * (z.ndim - 2))
    return float((dist.argmin(-1) == own).mean())


def next_task_latents(means: np.ndarray, shape: tuple) -> np.ndarray:
    """Every step of task i given task (i + 1) mod n's mean z: means [task, latent] -> an
    array of `shape` [task, ..., latent]."""
    rolled = np.roll(means, -1, axis=0)
    return np.broadcast_to(rolled.reshape((means.shape[0],) + (1,) * (len(shape) - 2) +
                                          (means.shape[1],)), shape)


def make_world_model_probe(wm, wm_cfg):
    """-> probe(params, data): one seed's world model on the training data ({observations,
    actions, rewards, next_observations}: [task, episode, T, ...]) -> this module's JSON
    fields. The encoder and the reward decoder compile once, for every seed: the parameters
    and arrays are arguments, not constants baked into the programs."""
    from metadt_jax.algos.meta_dt.train_transformer import encode_episodes
    encode = jax.jit(lambda p, o, a, r, n: encode_episodes(wm, p, wm_cfg, o, a, r, n))
    reward_of = jax.jit(lambda p, o, a, n, zz: wm.apply(p, o, a, n, zz, method=wm.decode).reward)
    h = wm_cfg.context_horizon

    def probe(params, data) -> dict:
        obs, actions = data["observations"], data["actions"]
        rewards, next_obs = data["rewards"], data["next_observations"]
        z = np.asarray(encode(params, obs, actions, rewards, next_obs))
        means = task_mean_latents(z, h)
        decode = lambda zz: reward_of(params, obs, actions, next_obs, zz)
        r = np.asarray(rewards)[:, :, h:]
        rmse = lambda pred: float(np.sqrt(np.mean(np.square(np.asarray(pred)[:, :, h:] - r))))
        return {"z_task_accuracy": round(nearest_task_accuracy(z[:, :, h:], means), 4),
                "reward_rmse_own_z": round(rmse(decode(jnp.asarray(z))), 4),
                "reward_rmse_swapped_z": round(rmse(decode(jnp.asarray(
                    next_task_latents(means, z.shape)))), 4),
                "reward_rms": round(float(np.sqrt(np.mean(np.square(r)))), 4)}

    return probe


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.context_probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_trained_run_arguments(p)
    args = p.parse_args(argv)
    from experiments.run import UsageError, error_exit, parse_overrides
    try:
        from metadt_jax.algos.meta_dt.stages import load_trained
        from metadt_jax.algos.meta_dt.train_world_model import make_world_model
        from metadt_jax.configs import resolve
        cfg = resolve(args.env, args.preset, dataset=args.dataset, num_seeds=args.num_seeds,
                      overrides=parse_overrides(args.set))
        trained = load_trained(cfg, args.cache)
        if trained.params.world_model is None:
            raise UsageError("this config trains no world model (meta_dt.use_context=false "
                             "with meta_dt.prompt_selection=random): nothing to probe")
        probe = make_world_model_probe(make_world_model(cfg.world_model, trained.env.obs_dim),
                                       cfg.world_model)
        for i, seed in enumerate(trained.seeds):
            params = jax.tree.map(lambda x: x[i], trained.params.world_model)
            print(json.dumps({"env": args.env, "seed": seed,
                              "decoders": cfg.world_model.decoders,
                              **probe(params, trained.train_data)}), flush=True)
    except (Exception, KeyboardInterrupt) as err:
        return error_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
