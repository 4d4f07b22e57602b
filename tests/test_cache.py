"""The cache's stage hashes (metadt_jax/cache.py): pinned for the paper and default presets, so
that a change to the code's layout never invalidates a cache or a `policies.npz` made before it,
and which configs each hash is made of."""
import dataclasses
import json
import os

import envs
from envs import ENVS
from metadt_jax.algos.td.stages import corro_stage_hashes, csro_stage_hash
from metadt_jax.cache import (baseline_hash, data_stage_hash, sac_stage_hash, transformer_hash,
                              world_model_hash)
from metadt_jax.configs import ALGORITHMS, DATASETS, resolve

# Written on 2026-12-22 by the code before the layers of metadt_jax/algos existed: per
# "env/preset", the data and SAC hashes, and per "dataset/seeds<n>" the world model's, each
# Meta-DT-family algorithm's transformer, CORRO's three stages and CSRO's. Changed on purpose
# since: the prompted models of cheetah_vel/paper (meta_dt, wo_com, wo_context), when that
# preset took the original's prompt windows (configs/presets.py, ORIGINAL_PROMPT_RULE), and
# every cheetah_vel/paper hash below SAC's, when that preset's Medium rule became a normalised
# score (MEASURED_MEDIUM_RULE), and every Meta-World paper hash below SAC's, when that preset
# came to score every 5th SAC checkpoint (sac.score_every).
PINNED = json.load(open(os.path.join(os.path.dirname(__file__), "stage_hashes.json")))


def _hashes(env_name: str, preset: str, algos) -> dict:
    env = envs.make(env_name)
    row = {}
    for dataset in DATASETS:
        for n in (1, 5):
            seeds = list(range(n))
            group = row.setdefault(f"{dataset}/seeds{n}", {})
            for algo in algos:
                cfg = resolve(env_name, preset, algo=algo, dataset=dataset, num_seeds=n)
                data_hash = data_stage_hash(env, cfg.sac, cfg.data)
                row.setdefault("data", data_hash)
                row.setdefault("sac", sac_stage_hash(env, cfg.sac, cfg.data))
                family = ALGORITHMS.get(algo).family
                if family == "meta_dt":
                    wm = world_model_hash(data_hash, cfg, seeds)
                    group["world_model"] = wm
                    group[algo] = transformer_hash(wm, cfg)
                elif algo == "corro":
                    group[algo] = list(corro_stage_hashes(cfg, baseline_hash(data_hash, cfg,
                                                                           seeds)))
                else:
                    group[algo] = csro_stage_hash(cfg, baseline_hash(data_hash, cfg, seeds))
    return row


def test_stage_hashes_of_the_paper_and_default_presets_are_the_pinned_ones():
    assert sorted(PINNED) == sorted(f"{e}/{p}" for e in ENVS.names()
                                    for p in ("paper", "default"))
    for key, want in PINNED.items():
        algos = sorted(set(want["medium/seeds1"]) - {"world_model"})
        assert algos == ALGORITHMS.names()
        got = _hashes(*key.split("/"), algos)
        changed = [f"{key} {name}" for name in want if got.get(name) != want[name]]
        changed += [f"{key} {group} {stage}: {got[group].get(stage)} != {h}"
                    for group in want if isinstance(want[group], dict)
                    for stage, h in want[group].items() if got[group].get(stage) != h]
        assert not changed, changed


def test_the_medium_rule_is_part_of_the_data_hash_and_not_of_the_sac_hash():
    env = envs.make("cheetah_vel")
    cfg = resolve("cheetah_vel", "paper")
    assert cfg.data.medium_checkpoint_steps == () and cfg.data.medium_low == 0.8
    rules = [cfg.data] + [dataclasses.replace(cfg.data, **change) for change in (
        {"medium_checkpoint_steps": (60000,)}, {"medium_checkpoint_steps": (62000,)},
        {"medium_checkpoint_steps": (60000,) * 49 + (62000,)},
        {"medium_low": 0.7, "medium_high": 0.7}, {"medium_low": 1 / 3, "medium_high": 1 / 2},
        {"episodes_per_task": 50})]
    assert len({data_stage_hash(env, cfg.sac, d) for d in rules}) == len(rules)
    assert len({sac_stage_hash(env, cfg.sac, d) for d in rules}) == 1
    # What SAC or its scores depend on is part of both.
    for sac, data in ((dataclasses.replace(cfg.sac, total_steps=400000), cfg.data),
                      (cfg.sac, dataclasses.replace(cfg.data, seed=1)),
                      (cfg.sac, dataclasses.replace(cfg.data, rollout_actions="stochastic"))):
        assert sac_stage_hash(env, sac, data) != sac_stage_hash(env, cfg.sac, cfg.data)
        assert data_stage_hash(env, sac, data) != data_stage_hash(env, cfg.sac, cfg.data)
