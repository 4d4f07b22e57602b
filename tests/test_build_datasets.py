"""The data stage's Medium rule and the SAC record it picks from (metadt_jax/collect/
build_datasets.py): which checkpoint each rule takes, and the record's file (the hashes a rule
is part of: tests/test_cache.py)."""
import dataclasses
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import envs
from envs import ENVS
from metadt_jax.collect.build_datasets import (SACRecord, load_sac_record, load_sac_scores,
                                               medium_checkpoints, medium_rule_text,
                                               save_sac_record, save_sac_scores,
                                               score_sac_record, select_dataset_policies,
                                               select_medium)
from metadt_jax.collect.data_stage import finite_episode_counts
from metadt_jax.collect.sac import Actor
from metadt_jax.configs import MEASURED_MEDIUM_RULE, ORIGINAL_MEDIUM_STEPS, SACConfig, resolve
from metadt_jax.configs.stages import scored_checkpoints
from metadt_jax.core.errors import ConfigError, DatasetError, NonFiniteError


def _record(n_tasks: int, n_ckpt: int, seed: int = 0) -> SACRecord:
    """A SAC record whose actor leaf [task, checkpoint, 2] holds (task, checkpoint), so a test
    sees which checkpoint was picked; the scores rise with the checkpoint from R_random."""
    rng = np.random.default_rng(seed)
    ids = np.stack(np.meshgrid(np.arange(n_tasks), np.arange(n_ckpt), indexing="ij"), -1)
    scores = -100 + np.cumsum(rng.uniform(0, 2, (n_tasks, n_ckpt)), 1)
    return SACRecord({"layer": {"kernel": ids.astype(np.float32)}},
                     {"checkpoint_scores": scores.tolist(),
                      "random_return": [-100.0] * n_tasks, "sac_seconds": 1.0,
                      "after_sac_seconds": {"scoring": 0.5},
                      "final_training_episode_return": [0.0] * n_tasks})


def test_fixed_checkpoints_one_for_every_task_or_one_per_task():
    scores = np.array([[-10.0, -6.0, -5.5, -3.0, 0.0], [-10.0, -9.0, -2.0, -1.0, 0.0]])
    r_random = np.array([-10.0, -10.0])
    assert select_medium(scores, r_random, 1 / 3, 1 / 2, 3)[0].tolist() == [3, 3]
    assert select_medium(scores, r_random, 1 / 3, 1 / 2, np.array([1, 2]))[0].tolist() == [1, 2]
    # The normalised window: nearest 5/12 in [1/3, 1/2]; normalised = (R + 10) / 10.
    ids, normalised = select_medium(scores, r_random, 1 / 3, 1 / 2)
    assert ids.tolist() == [1, 1] and normalised[0, 1] == pytest.approx(0.4)
    # low = high asks for one normalised score: the nearest checkpoint (none is in range).
    data = dataclasses.replace(resolve("point_robot", "smoke").data, medium_low=0.7,
                               medium_high=0.7)
    assert medium_checkpoints(scores, r_random, data, 40)[0].tolist() == [3, 2]
    # Env steps name checkpoints: checkpoint i holds the actor after (i + 1) x save_every.
    data = dataclasses.replace(data, medium_checkpoint_steps=(80, 120))
    assert medium_checkpoints(scores, r_random, data, 40)[0].tolist() == [1, 2]
    assert medium_rule_text(data) == "per-task checkpoints at 80-120 env steps"


# Cheetah-Vel's paper preset takes a measured normalised score instead (its own test below).
ORIGINAL_STEP_ENVS = sorted(set(ORIGINAL_MEDIUM_STEPS) - {"cheetah_vel"})


@pytest.mark.parametrize("env_name", ORIGINAL_STEP_ENVS)
def test_the_paper_preset_picks_the_original_checkpoints(env_name):
    """Every env whose original code fixes its Medium checkpoints (get_datasets.py) takes them
    in the paper preset: the same step on every task, or each task id's own step."""
    cfg = resolve(env_name, "paper")
    steps = ORIGINAL_MEDIUM_STEPS[env_name]
    assert cfg.data.medium_checkpoint_steps == steps
    env_class = ENVS.get(env_name)
    n_tasks = env_class.n_train_tasks + env_class.n_test_tasks
    n_ckpt = cfg.sac.total_steps // cfg.sac.save_every
    want = np.broadcast_to(np.asarray(steps), (n_tasks,))
    policies = select_dataset_policies(_record(n_tasks, n_ckpt), cfg.sac, cfg.data)
    assert policies.summary["medium_checkpoint_step"] == want.tolist()
    picked = policies.medium["layer"]["kernel"]                    # [task, 2] = (task, ckpt)
    np.testing.assert_array_equal(picked[:, 0], np.arange(n_tasks))
    np.testing.assert_array_equal(picked[:, 1], want // cfg.sac.save_every - 1)
    np.testing.assert_array_equal(policies.expert["layer"]["kernel"][:, 1], n_ckpt - 1)


def test_the_cheetah_vel_paper_preset_picks_per_task_the_checkpoint_nearest_its_score():
    """Cheetah-Vel's Medium rule (MEASURED_MEDIUM_RULE): per task the checkpoint whose
    normalised return is nearest 0.8, whatever its env step; the original's 60k on every task
    and the paper's 1/3-1/2 rule are each a --set away and pick other checkpoints."""
    cfg = resolve("cheetah_vel", "paper")
    assert MEASURED_MEDIUM_RULE == dict(medium_checkpoint_steps=(), medium_low=0.8,
                                        medium_high=0.8)
    assert (cfg.data.medium_checkpoint_steps, cfg.data.medium_low,
            cfg.data.medium_high) == ((), 0.8, 0.8)
    assert medium_rule_text(cfg.data) == "the checkpoint whose normalised return is nearest 0.8"
    n_tasks, n_ckpt = 50, cfg.sac.total_steps // cfg.sac.save_every
    record = _record(n_tasks, n_ckpt)
    # Hand-computed pick: R_random = -100 and R_expert = the last checkpoint's score.
    scores = np.asarray(record.summary["checkpoint_scores"])
    normalised = (scores + 100) / (scores[:, -1:] + 100)
    want = np.abs(normalised - 0.8).argmin(1)
    assert len(set(want.tolist())) > 1                     # the tasks pick different steps
    policies = select_dataset_policies(record, cfg.sac, cfg.data)
    np.testing.assert_array_equal(policies.medium["layer"]["kernel"][:, 1], want)
    assert policies.summary["medium_checkpoint_step"] == ((want + 1) * cfg.sac.save_every).tolist()
    original = resolve("cheetah_vel", "paper",
                       overrides={"data": {"medium_checkpoint_steps": [60000]}})
    assert select_dataset_policies(record, cfg.sac, original.data).summary[
        "medium_checkpoint_step"] == [60000] * n_tasks
    text_rule = resolve("cheetah_vel", "paper", overrides={"data": {
        "medium_low": 1 / 3, "medium_high": 1 / 2}})
    assert medium_rule_text(text_rule.data) == ("the checkpoint whose normalised return is "
                                                "nearest 0.417 within [0.333, 0.5]")
    # The record's scores rise with the checkpoint, so the lower score is an earlier one.
    text_steps = np.asarray(select_dataset_policies(record, cfg.sac, text_rule.data).summary[
        "medium_checkpoint_step"])
    assert np.all(text_steps < np.asarray(policies.summary["medium_checkpoint_step"]))


def test_the_paper_preset_keeps_the_papers_rule_where_the_original_fixes_none():
    for env_name in ("point_robot", "sweep", "door_lock"):
        assert resolve(env_name, "paper").data.medium_checkpoint_steps == ()
    for env_name in ("cheetah_vel", "point_robot"):      # the CPU presets: the paper's rule
        assert resolve(env_name, "default").data.medium_checkpoint_steps == ()


def test_medium_steps_are_checked_against_the_sac_run_and_the_task_count():
    for value, accepted in (([60000] * 3, "\\[\\] \\(the normalised-return rule\\), one step "
                                          "for every task or one per task \\(50 steps\\)"),
                            ([61000], "multiples of sac.save_every \\(2000\\) up to "
                                      "sac.total_steps \\(500000\\)"),
                            ([502000], "multiples of sac.save_every"),
                            ("60k", "a list of integers"), ([60000.0], "a list of integers")):
        with pytest.raises(ConfigError, match=f"data.medium_checkpoint_steps must be {accepted}"):
            resolve("cheetah_vel", "paper", overrides={"data": {"medium_checkpoint_steps": value}})
    # One integer is one step for every task; JSON's list is the config's tuple.
    assert resolve("cheetah_vel", "paper", overrides={"data": {"medium_checkpoint_steps": 62000}}
                   ).data.medium_checkpoint_steps == (62000,)
    assert resolve("cheetah_vel", "paper", overrides={"data": {"medium_checkpoint_steps": []}}
                   ).data.medium_checkpoint_steps == ()


def test_sac_record_file_round_trip_and_refusals(tmp_path):
    """The checkpoints' archive (written before they are scored) and the scores' file
    beside it give back the record; each refuses another run's."""
    record = _record(50, 4)
    path, scores = str(tmp_path / "checkpoints.npz"), str(tmp_path / "scores.json")
    split = envs.make("point_robot").task_split()
    save_sac_record(path, record, "abc", split)
    trained = load_sac_record(path, "abc", split)
    assert set(record.summary) - set(trained.summary) == {"random_return", "checkpoint_scores",
                                                          "after_sac_seconds"}
    save_sac_scores(scores, record, "abc")
    loaded = load_sac_scores(scores, trained, "abc")
    assert loaded.summary == record.summary
    with pytest.raises(DatasetError, match="SAC scores .* made for config 'abc', this run has "
                                           "'xyz'"):
        load_sac_scores(scores, trained, "xyz")
    assert jax.tree.structure(loaded.checkpoints) == jax.tree.structure(record.checkpoints)
    jax.tree.map(np.testing.assert_array_equal, loaded.checkpoints, record.checkpoints)
    # The same choice from the file as from memory (the scores survive JSON exactly).
    data = resolve("point_robot", "smoke").data
    cfg = resolve("point_robot", "smoke").sac
    assert select_dataset_policies(loaded, cfg, data).summary == \
        select_dataset_policies(record, cfg, data).summary
    with pytest.raises(DatasetError, match="SAC checkpoints .* made for config 'abc', this "
                                           "run has 'xyz'"):
        load_sac_record(path, "xyz", split)
    with pytest.raises(DatasetError, match="made for another task split"):
        load_sac_record(path, "abc", dataclasses.replace(split, test_ids=split.test_ids[:-1]))
    open(path, "wb").write(b"not a zip")
    with pytest.raises(DatasetError, match="SAC checkpoints .* cannot be read"):
        load_sac_record(path, "abc", split)


def test_a_nan_checkpoint_stops_the_scoring_naming_its_task():
    """Scoring is where a diverging simulation shows after SAC: a NaN score or R_random stops
    the stage (NonFiniteError) naming the task, instead of picking a Medium checkpoint by it."""
    env = envs.make("point_robot")
    cfg = resolve("point_robot", "smoke")
    sac = dataclasses.replace(cfg.sac, score_episodes=1, random_episodes=1)
    split = env.task_split()
    n_tasks, n_ckpt = 50, 2
    actor = Actor(sac.hidden, env.act_dim).init(jax.random.key(0), np.zeros(env.obs_dim))
    # Every task's two checkpoints are this actor; task 7's second one is all NaN.
    checkpoints = jax.tree.map(lambda x: np.broadcast_to(x, (n_tasks, n_ckpt) + x.shape).copy(),
                               actor)
    for leaf in jax.tree.leaves(checkpoints):
        leaf[7, 1] = np.nan
    trained = SACRecord(checkpoints, {"sac_seconds": 1.0})
    with pytest.raises(NonFiniteError, match=r"checkpoint scoring episodes became NaN or inf "
                                             r"on 1 of 50 tasks \(ids \[7\]\)"):
        score_sac_record(env, split, sac, cfg.data, trained)


def test_score_every_scores_every_nth_checkpoint_and_the_last(tmp_path):
    """sac.score_every = n scores checkpoints n-1, 2n-1, ... and the last; the others' scores
    are None in the record (strict JSON), the normalised rule never picks them, a fixed Medium
    step may name one (its normalised score is then None), and the finite-episode count is of
    the scored ones. The default scores every checkpoint; n < 1 is refused."""
    assert scored_checkpoints(11, 5) == (4, 9, 10)
    assert scored_checkpoints(4, SACConfig().score_every) == (0, 1, 2, 3)
    with pytest.raises(ConfigError, match="sac.score_every"):
        resolve("point_robot", "smoke", overrides={"sac": {"score_every": 0}})

    env = envs.make("point_robot")
    cfg = resolve("point_robot", "smoke", overrides={"sac": {
        "total_steps": 160, "save_every": 40, "score_every": 3, "score_episodes": 1,
        "random_episodes": 1}})
    split = env.task_split()
    n_tasks = len(split.train_ids) + len(split.test_ids)
    actor = Actor(cfg.sac.hidden, env.act_dim).init(jax.random.key(0), np.zeros(env.obs_dim))
    checkpoints = jax.tree.map(lambda x: np.broadcast_to(x, (n_tasks, 4) + x.shape).copy(), actor)
    record = score_sac_record(env, split, cfg.sac, cfg.data, SACRecord(checkpoints, {}))
    table = record.summary["checkpoint_scores"]
    assert [[v is None for v in row] for row in table] == [[True, True, False, False]] * n_tasks
    assert np.isfinite([row[2:] for row in table]).all()
    scores_file = str(tmp_path / "scores-every3.json")
    save_sac_scores(scores_file, record, "abc")
    assert load_sac_scores(scores_file, SACRecord(checkpoints, {}), "abc").summary == \
        record.summary

    picked = select_dataset_policies(record, cfg.sac, cfg.data)         # the 1/3-1/2 rule
    assert set(picked.summary["medium_checkpoint"]) <= {2, 3}
    assert None not in picked.summary["medium_normalised_return"]
    assert isinstance(picked.summary["medium_in_range"], bool)
    fixed = dataclasses.replace(cfg.data, medium_checkpoint_steps=(40,))   # checkpoint 0
    picked = select_dataset_policies(record, cfg.sac, fixed)
    assert picked.summary["medium_checkpoint"] == [0] * n_tasks
    assert picked.summary["medium_normalised_return"] == [None] * n_tasks
    assert picked.summary["medium_in_range"] is None
    counts = finite_episode_counts(cfg, env, picked.summary,
                                   SimpleNamespace(rewards=np.zeros((n_tasks, 2, 20))))
    assert counts["checkpoint_scoring"] == n_tasks * 2 * cfg.sac.score_episodes
