"""The algorithm registry (metadt_jax/configs/algorithms.py and the families that fill it): a
TD baseline defined here, in this module alone, joins `--algo` through one registration and
runs end to end on the smoke preset."""
import dataclasses
import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from metadt_jax.algos.common import FAMILIES
from metadt_jax.algos.td.stages import TD_STAGES, PolicyStage, StageInputs, register_td_baseline
from metadt_jax.algos.td.td_agent import (TDPolicy, gather, make_td3bc, sample_batch_tasks,
                                          sample_in_tasks, td_batch)
from metadt_jax.cache import model_stage_dir
from metadt_jax.configs import ALGORITHMS, resolve, stage_hash
from metadt_jax.core.checks import check
from metadt_jax.core.errors import ConfigError
from metadt_jax.pipeline import run


@dataclasses.dataclass(frozen=True)
class BlindConfig:
    """A baseline that infers no task: z = 0 for every transition."""
    latent_dim: int = 4
    exploration: str = "policy"    # few-shot episode 1: its own policy (the TD evaluator's)


class BlindState(NamedTuple):
    td: object
    key: jax.Array


def blind_stages(inputs: StageInputs) -> PolicyStage:
    """TD3+BC on [s, 0]: the family's agent, batches of the family's samplers, z all zeros."""
    started = time.perf_counter()
    cfg, td_cfg = inputs.cfg, inputs.cfg.td
    latent, per_task = cfg.blind.latent_dim, td_cfg.batch_size // td_cfg.meta_batch
    agent = make_td3bc(td_cfg, inputs.obs_dim, inputs.act_dim, latent)

    def init(key):
        return BlindState(agent.init(key), jax.random.fold_in(key, 1))

    def run_steps(state, data, stats, n_steps):
        n_tasks = data["rewards"].shape[0]

        def batch(key):
            k_task, k_in = jax.random.split(key)
            tasks = sample_batch_tasks(k_task, n_tasks, td_cfg.meta_batch)
            return td_batch(stats, *gather(data, *sample_in_tasks(k_in, data, tasks, per_task)),
                            jnp.zeros((tasks.shape[0], latent)))

        def iteration(state, _):
            key, k_batch, k_td = jax.random.split(state.key, 3)
            batches = jax.vmap(batch)(jax.random.split(k_batch, td_cfg.policy_freq))
            td, (critic, actor) = agent.iteration(state.td, batches, k_td)
            return BlindState(td, key), (critic, actor)

        state, (critic, actor) = jax.lax.scan(iteration, state, None,
                                              n_steps // td_cfg.policy_freq)
        return state, {"critic_loss": critic.mean(), "actor_loss": actor.mean()}

    config_hash = stage_hash(inputs.base_hash, td_cfg, cfg.blind, cfg.eval.eval_every, "blind")
    n_seeds = len(inputs.seeds)
    return PolicyStage(
        "blind", model_stage_dir(inputs.model_dir, "blind", config_hash), config_hash, agent,
        lambda params, x: jnp.zeros(x.shape[:-1] + (latent,)), jax.jit(jax.vmap(init)),
        jax.jit(jax.vmap(run_steps, in_axes=(0, None, None, None)), static_argnums=3),
        lambda state: (), lambda state: TDPolicy(state.td.actor, jnp.zeros((n_seeds, 1)),
                                                 inputs.stats), started)


def blind_presets(env: str):
    return {"smoke": {"blind": dict(latent_dim=2)}}


def check_blind(cfg) -> None:
    check(cfg.blind.latent_dim >= 1, "blind.latent_dim", "an integer >= 1", cfg.blind.latent_dim)


@pytest.fixture
def blind():
    register_td_baseline("blind", BlindConfig, blind_stages, blind_presets, check_blind)
    yield
    ALGORITHMS.unregister("blind")
    TD_STAGES.unregister("blind")


def test_a_td_baseline_of_this_module_runs_end_to_end(blind, tmp_path):
    cfg = resolve("point_robot", "smoke", algo="blind", num_seeds=2)
    assert (cfg.blind.latent_dim, cfg.td.steps) == (2, 40)   # its preset, the family's td one
    assert ALGORITHMS.get("blind").family == "td" and "td" in FAMILIES
    assert json.loads(json.dumps(cfg.to_dict()))["blind"] == {"latent_dim": 2,
                                                               "exploration": "policy"}
    with pytest.raises(ConfigError, match="blind.latent_dim must be an integer >= 1; got 0"):
        resolve("point_robot", "smoke", algo="blind", overrides={"blind": {"latent_dim": 0}})
    with pytest.raises(ConfigError, match="unknown blind field"):
        resolve("point_robot", "smoke", algo="blind", overrides={"blind": {"width": 3}})
    results = run(cfg, str(tmp_path / "out"), cache=str(tmp_path / "cache"), progress=False)
    assert results["algo"] == "blind" and results["seeds"] == [0, 1]
    assert np.isfinite(results["test_return_per_seed"]).all()
    assert set(results["stage_seconds"]) == {"datasets", "blind", "evaluation"}
    # A second run loads the trained stage instead of training it again.
    again = run(cfg, str(tmp_path / "again"), cache=str(tmp_path / "cache"), progress=False)
    assert again["test_return_per_seed"] == results["test_return_per_seed"]
    assert again["meta_dt_loss_curve"] == results["meta_dt_loss_curve"]


def test_every_algorithm_names_a_registered_family():
    for name in ALGORITHMS.names():
        assert ALGORITHMS.get(name).family in FAMILIES, name
    assert {"meta_dt", "dt", "prompt_dt", "generalized_dt", "wo_context", "wo_com",
            "wo_prompt", "corro", "csro"} == set(ALGORITHMS.names())
