"""Where the complementary prompt's windows fall (paper Eq. 4, Algorithm 3): the world-model
error of every k-step window of each training task's demo trajectories (its
`meta_dt.demo_trajectories` highest-return episodes of the run's dataset), under each seed's
trained world model, as the transformer's training prompts are drawn from them.

    python -m experiments.prompt_windows --env cheetah_vel --cache CACHE [--preset paper]
                                         [--num-seeds 5] [--set STAGE.FIELD=VALUE ...]

The run (env, preset, seeds and --set values) must have been trained in CACHE. Prints one JSON
line per seed: how many argmax windows start before the context horizon h (their z comes from
a zero-padded context), the quartiles of the argmax start over windows from h on, the median
share of the error mass in the first h windows and in the windows from h up to step
`--early` (what proportional selection from h draws from there).
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from experiments.cli_types import add_trained_run_arguments, positive_int


def window_placement(sums: np.ndarray, h: int, early: int) -> dict:
    """sums [..., W]: each demo trajectory's window error sums (W = T - k + 1 windows) ->
    where the argmax falls, from any step and from step h, and the error's mass shares."""
    flat = sums.reshape(-1, sums.shape[-1])
    total = flat.sum(-1)
    from_h = flat[:, h:]
    argmax_any = flat.argmax(-1)
    argmax_from_h = from_h.argmax(-1) + h
    return {"demos": int(flat.shape[0]),
            "argmax_before_h": int((argmax_any < h).sum()),
            "argmax_from_h_quartiles": np.percentile(argmax_from_h, [0, 25, 50, 75, 100])
            .round(1).tolist(),
            "mass_before_h_median": round(float(np.median(flat[:, :h].sum(-1) / total)), 4),
            f"mass_from_h_before_{early}_median": round(float(np.median(
                from_h[:, :early - h].sum(-1) / from_h.sum(-1))), 4)}


def trained_demo_window_sums(cfg, trained) -> np.ndarray:
    """[seed, task, demo, W] window error sums of the training tasks' demo trajectories."""
    from metadt_jax.algos.meta_dt.train_transformer import demo_trajectory_ids, demo_window_sums
    from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train
    env, data = trained.env, trained.train_data
    arrays = [data[name] for name in ("observations", "actions", "rewards", "next_observations")]
    ids = demo_trajectory_ids(cfg.meta_dt, data["rewards"])
    wm = make_world_model_train(cfg.world_model, env.obs_dim).model
    per_seed = lambda params: demo_window_sums(wm, params, cfg.world_model, cfg.meta_dt, ids,
                                               *arrays)
    return np.asarray(jax.jit(jax.vmap(per_seed))(trained.params.world_model))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.prompt_windows", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_trained_run_arguments(p)
    p.add_argument("--early", type=positive_int, default=25,
                   help="the step that ends the start-up, for the mass share (default 25)")
    args = p.parse_args(argv)
    from experiments.run import UsageError, error_exit, parse_overrides
    try:
        from metadt_jax.algos.meta_dt.stages import load_trained
        from metadt_jax.configs import resolve
        cfg = resolve(args.env, args.preset, dataset=args.dataset, num_seeds=args.num_seeds,
                      overrides=parse_overrides(args.set))
        import envs
        h = cfg.world_model.context_horizon
        windows = envs.make(cfg.env).episode_len - cfg.meta_dt.prompt_len + 1
        if not h < args.early <= windows:
            raise UsageError(f"--early must be in ({h}, {windows}] (above the context horizon "
                             f"h, at most the number of prompt windows); got {args.early}")
        trained = load_trained(cfg, args.cache)
        sums = trained_demo_window_sums(cfg, trained)
        for seed, seed_sums in zip(trained.seeds, sums):
            print(json.dumps({"env": args.env, "seed": seed, "h": h,
                              **window_placement(seed_sums, h, args.early)}), flush=True)
    except (Exception, KeyboardInterrupt) as err:
        return error_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
