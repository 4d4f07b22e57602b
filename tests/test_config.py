import dataclasses
import json

import mujoco
import pytest

import envs
from envs import UnknownNameError
from metadt_jax.configs import resolve, stage_hash
from metadt_jax.core.errors import ConfigError


def test_paper_presets_follow_tables_4_and_6():
    pr = resolve("point_robot", "paper")
    assert (pr.sac.total_steps, pr.sac.warmup_steps, pr.sac.save_every) == (2000, 100, 40)
    assert (pr.meta_dt.seq_len, pr.meta_dt.prompt_len, pr.meta_dt.lr, pr.meta_dt.steps) == \
        (8, 3, 1e-4, 100000)
    for env, warmup, lr, steps in (("cheetah_vel", 2000, 5e-5, 100000),
                                   ("cheetah_dir", 10000, 6e-6, 100000),
                                   ("ant_dir", 2000, 5e-5, 500000),
                                   ("hopper_param", 10000, 5e-5, 100000),
                                   ("walker_param", 2000, 5e-5, 100000)):
        c = resolve(env, "paper")
        assert (c.sac.total_steps, c.sac.warmup_steps, c.sac.save_every) == \
            (500000, warmup, 2000)
        # One gradient update per env step (Table 4's schedule), with envs in lock step.
        assert c.sac.updates_per_iteration == c.sac.envs_per_task == 50
        assert (c.meta_dt.seq_len, c.meta_dt.prompt_len, c.meta_dt.lr, c.meta_dt.steps) == \
            (20, 5, lr, steps)
        assert c.world_model.context_horizon == 4 and c.meta_dt.batch_size == 128
    for env, lr in (("reach", 1e-7), ("sweep", 1e-6), ("door_lock", 1e-6)):   # Tables 4 and 7
        c = resolve(env, "paper")
        assert (c.sac.total_steps, c.sac.warmup_steps, c.sac.save_every) == \
            (200000, 5000, 1000)
        assert c.data.episodes_per_task == 300
        assert (c.meta_dt.seq_len, c.meta_dt.prompt_len, c.meta_dt.lr, c.meta_dt.steps) == \
            (20, 5, lr, 500000)


def test_paper_presets_for_expert_and_mixed_follow_table_6():
    # Table 6, Expert and Mixed blocks: Meta-DT (lr, steps); Medium values in brackets differ
    # on Point-Robot (100k), Cheetah-Vel (100k) and Cheetah-Dir (6e-6, 100k).
    for env, lr, steps in (("point_robot", 1e-4, 300000), ("cheetah_vel", 5e-5, 200000),
                           ("cheetah_dir", 5e-5, 300000), ("ant_dir", 5e-5, 500000),
                           ("hopper_param", 5e-5, 100000), ("walker_param", 5e-5, 100000)):
        for dataset in ("expert", "mixed"):
            c = resolve(env, "paper", dataset=dataset)
            assert (c.meta_dt.lr, c.meta_dt.steps) == (lr, steps), (env, dataset)
    # The user's --set still wins, and the default preset has no per-dataset values.
    c = resolve("cheetah_dir", "paper", dataset="expert", overrides={"meta_dt": {"steps": 7000}})
    assert (c.meta_dt.lr, c.meta_dt.steps) == (5e-5, 7000)
    assert resolve("cheetah_dir", "default", dataset="expert").meta_dt == \
        resolve("cheetah_dir", "default", dataset="medium").meta_dt


def test_dataset_rollouts_act_as_the_originals_did_per_env():
    # get_datasets.py: select_action(state, evaluate) with evaluate False on Point-Robot only,
    # i.e. sampled actions there and the mode tanh(mean) on MuJoCo and Meta-World, in every
    # preset; --set still chooses.
    for preset in ("paper", "default", "smoke"):
        assert resolve("point_robot", preset).data.rollout_actions == "stochastic"
        for env in ("cheetah_vel", "cheetah_dir", "ant_dir", "ant_dir_ood", "hopper_param",
                    "walker_param", "reach", "sweep", "door_lock"):
            assert resolve(env, preset).data.rollout_actions == "deterministic", (env, preset)
    assert resolve("cheetah_vel", "smoke").data.episodes_per_task == 4
    c = resolve("cheetah_vel", "paper", overrides={"data": {"rollout_actions": "stochastic"}})
    assert c.data.rollout_actions == "stochastic"


def test_algorithms_are_configs_of_one_backbone():
    base = resolve("point_robot", "smoke").meta_dt
    dt = resolve("point_robot", "smoke", algo="dt").meta_dt
    assert (dt.use_context, dt.use_prompt) == (False, False)
    assert resolve("point_robot", "smoke", algo="wo_context").meta_dt.use_prompt
    assert resolve("point_robot", "smoke", algo="wo_com").meta_dt.prompt_selection == "random"
    assert base.seq_len == dt.seq_len and base.lr == dt.lr


def test_overrides_and_errors():
    c = resolve("point_robot", "smoke", overrides={"meta_dt": {"steps": 200}})
    assert c.meta_dt.steps == 200
    with pytest.raises(ConfigError, match="unknown meta_dt field"):
        resolve("point_robot", "smoke", overrides={"meta_dt": {"stepz": 1}})
    with pytest.raises(ConfigError, match="unknown config stage"):
        resolve("point_robot", "smoke", overrides={"trainer": {"steps": 1}})
    with pytest.raises(UnknownNameError, match="valid presets: default, paper, smoke"):
        resolve("point_robot", "fast")


@pytest.mark.parametrize("stage, field, value, message", [
    # A --set value is JSON: each of these parses, and each is of the wrong type.
    ("meta_dt", "lr", "abc", "meta_dt.lr must be a finite number; got 'abc'"),
    ("meta_dt", "lr", float("nan"), "meta_dt.lr must be a finite number; got nan"),
    ("meta_dt", "seq_len", 8.0, "meta_dt.seq_len must be an integer; got 8.0"),
    ("meta_dt", "steps", True, "meta_dt.steps must be an integer; got True"),
    ("meta_dt", "use_context", "no", "meta_dt.use_context must be true or false; got 'no'"),
    ("world_model", "context_horizon", None,
     "world_model.context_horizon must be an integer; got None"),
    ("split", "train_tasks", "x", "split.train_tasks must be an integer; got 'x'"),
    ("meta_dt", "z_layout", 1, "meta_dt.z_layout must be a string; got 1"),
    # Out of range (n_heads = 0 once divided d_model by zero).
    ("meta_dt", "n_heads", 0, "meta_dt.n_heads must be an integer >= 1; got 0"),
    ("meta_dt", "mlp_dim", 0, "meta_dt.mlp_dim must be an integer >= 1; got 0"),
    ("world_model", "decoder_layers", -1, "world_model.decoder_layers must be an integer >= 0"),
    ("world_model", "input_embed_dim", 0, "world_model.input_embed_dim must be an integer >= 1"),
    ("sac", "gamma", 1.0, r"sac.gamma must be in \[0, 1\); got 1.0"),
    ("sac", "tau", 0.0, r"sac.tau must be in \(0, 1\]; got 0.0"),
    ("meta_dt", "weight_decay", -1e-4, "meta_dt.weight_decay must be >= 0"),
])
def test_wrong_types_and_ranges_are_one_config_error(stage, field, value, message):
    with pytest.raises(ConfigError, match=message):
        resolve("point_robot", "smoke", overrides={stage: {field: value}})


def test_an_int_is_a_float_and_a_zero_layer_decoder_is_linear():
    c = resolve("point_robot", "smoke", overrides={"meta_dt": {"lr": 1},
                                                    "world_model": {"decoder_layers": 0}})
    assert c.meta_dt.lr == 1 and c.world_model.decoder_layers == 0


def test_a_prompt_free_zero_shot_model_is_trained_only_where_prompts_are_the_agents_own():
    """meta_dt.zero_shot_model="prompt_free": a zero-shot Meta-DT run trains and evaluates a
    transformer without prompts (the original's --zero_shot model); few-shot runs, prompt-free
    algorithms and Prompt-DT's demonstrations are what they were."""
    from metadt_jax.cache import transformer_hash
    free = {"meta_dt": {"zero_shot_model": "prompt_free"}}

    def cfg(algo="meta_dt", mode="zero_shot", overrides=None):
        return resolve("point_robot", "smoke", algo=algo, mode=mode, overrides=overrides)

    assert not cfg(overrides=free).meta_dt.use_prompt
    assert cfg(mode="few_shot", overrides=free).meta_dt.use_prompt
    assert cfg().meta_dt.use_prompt                                  # the default: prompted
    assert not cfg("wo_com", overrides=free).meta_dt.use_prompt
    assert cfg("prompt_dt", overrides=free).meta_dt.use_prompt       # its own last k steps
    assert cfg("dt", overrides=free).meta_dt == dataclasses.replace(cfg("dt").meta_dt,
                                                                    zero_shot_model="prompt_free")
    # The few-shot model is shared by a prompted zero-shot run whatever the field says; the
    # prompt-free one is another model.
    few = transformer_hash("wm", cfg(mode="few_shot"))
    assert transformer_hash("wm", cfg(mode="few_shot", overrides=free)) == few
    assert transformer_hash("wm", cfg()) == few
    assert transformer_hash("wm", cfg(overrides=free)) != few
    with pytest.raises(ConfigError, match="zero_shot_model must be one of prompted, prompt_free"):
        cfg(overrides={"meta_dt": {"zero_shot_model": "none"}})


def test_prompt_min_start_is_part_of_the_model_and_bounded_by_the_episode():
    """meta_dt.prompt_min_start: a new transformer when set (the committed stage hashes, at
    its default 0, are unchanged: tests/stage_hashes.json), one ConfigError naming the range
    beyond the last window (Point-Robot: 20 steps, k = 2 in the smoke preset)."""
    from metadt_jax.cache import transformer_hash

    def cfg(value):
        return resolve("point_robot", "smoke", overrides={"meta_dt": {"prompt_min_start": value}})

    assert transformer_hash("wm", cfg(4)) != transformer_hash("wm", cfg(0))
    assert transformer_hash("wm", cfg(0)) == transformer_hash("wm", resolve("point_robot", "smoke"))
    assert cfg(18).meta_dt.prompt_min_start == 18
    for bad in (-1, 19):
        with pytest.raises(ConfigError, match=r"prompt_min_start must be an integer in "
                                              r"\[0, episode length - k\] \(= \[0, 18\]\)"):
            cfg(bad)


def test_cheetah_vel_paper_preset_takes_the_originals_prompt_windows():
    """Cheetah-Vel's paper preset draws prompt windows in proportion to the world model's error
    from step h = 4 on (measured better few-shot); the other envs' paper presets and every
    default keep Eq. 4; Prompt-DT keeps uniform windows from any step, and the models with no
    prompt carry the defaults (their hashes do not move with a prompt rule)."""
    from metadt_jax.configs.presets import ORIGINAL_PROMPT_RULE

    rule = lambda c: (c.meta_dt.prompt_selection, c.meta_dt.prompt_min_start)
    assert ORIGINAL_PROMPT_RULE == {"prompt_selection": "proportional", "prompt_min_start": 4}
    for dataset in ("medium", "expert", "mixed"):
        c = resolve("cheetah_vel", "paper", dataset=dataset)
        assert rule(c) == ("proportional", c.world_model.context_horizon) == ("proportional", 4)
    assert rule(resolve("cheetah_vel", "paper", algo="wo_context")) == ("proportional", 4)
    assert rule(resolve("cheetah_vel", "paper", algo="wo_com")) == ("random", 4)
    assert rule(resolve("cheetah_vel", "paper", algo="prompt_dt")) == ("random", 0)
    for algo in ("dt", "generalized_dt", "wo_prompt"):
        c = resolve("cheetah_vel", "paper", algo=algo)
        assert not c.meta_dt.use_prompt and rule(c) == ("argmax", 0), algo
    for env in ("point_robot", "cheetah_dir", "ant_dir", "hopper_param", "walker_param",
                "reach"):
        assert rule(resolve(env, "paper")) == ("argmax", 0), env
    assert rule(resolve("cheetah_vel", "default")) == ("argmax", 0)
    # Eq. 4 on Cheetah-Vel stays one --set away.
    c = resolve("cheetah_vel", "paper", overrides={"meta_dt": {"prompt_selection": "argmax",
                                                              "prompt_min_start": 0}})
    assert rule(c) == ("argmax", 0)


def test_cheetah_vel_paper_preset_reads_g_star_from_z_where_the_model_infers_z():
    """Cheetah-Vel's paper preset takes G* per step from z (measured better both modes) for
    Meta-DT and the ablations that keep z, so Table 5's gaps hold no G* effect; the variants
    without z, the other envs and the defaults keep the mean; the mean stays one --set away
    and evaluation settings leave the trained models' hashes alone."""
    from metadt_jax.cache import transformer_hash

    rule = lambda env, preset="paper", **kw: resolve(env, preset, **kw).eval.target_return
    for algo in ("meta_dt", "wo_com", "wo_prompt"):
        assert rule("cheetah_vel", algo=algo) == "max_mean_nearest_train_task_best", algo
    for algo in ("wo_context", "dt", "prompt_dt", "generalized_dt"):
        assert rule("cheetah_vel", algo=algo) == "train_task_best_mean", algo
    for env in ("point_robot", "cheetah_dir", "ant_dir", "hopper_param", "walker_param",
                "reach"):
        assert rule(env) == "train_task_best_mean", env
    assert rule("cheetah_vel", "default") == rule("cheetah_vel", "smoke") == "train_task_best_mean"
    mean = resolve("cheetah_vel", "paper",
                   overrides={"eval": {"target_return": "train_task_best_mean"}})
    assert mean.eval.target_return == "train_task_best_mean"
    paper = resolve("cheetah_vel", "paper")
    assert transformer_hash("wm", mean) == transformer_hash("wm", paper)


def test_stage_hash_changes_with_config():
    a, b = resolve("point_robot", "smoke"), resolve("point_robot", "default")
    assert stage_hash(a.sac) != stage_hash(b.sac)
    assert stage_hash(a.sac) == stage_hash(resolve("point_robot", "smoke", seed=3).sac)


def test_the_data_hash_holds_the_simulator_settings():
    """MJX data simulated under other physics or matmul precision never share a cache folder;
    an env without settings (Point-Robot) hashes its configs alone, as before they existed."""
    from metadt_jax.cache import data_stage_hash
    cfg = resolve("cheetah_vel", "paper")
    hashes = {data_stage_hash(envs.make("cheetah_vel", physics=physics, matmul_precision=p),
                              cfg.sac, cfg.data)
              for physics in ("fast", "exact") for p in ("highest", "default")}
    assert len(hashes) == 4
    point = resolve("point_robot", "smoke")
    assert data_stage_hash(envs.make("point_robot"), point.sac, point.data) == stage_hash(
        point.sac, point.data)


def test_sim_sets_the_physics_of_the_run_env_and_its_data_hash():
    """`--set sim.physics=exact` builds the env with the gym files' solver and integrator
    (hopper: RK4, 100 iterations) and so gives its data another cache folder; the defaults
    are the env's own."""
    from metadt_jax.cache import data_stage_hash
    from metadt_jax.configs import make_env
    fast = resolve("hopper_param", "paper")
    exact = resolve("hopper_param", "paper", overrides={"sim": {"physics": "exact"}})
    fast_env, exact_env = make_env(fast), make_env(exact)
    assert fast_env.simulator_settings() == {"physics": "fast", "matmul_precision": "highest"}
    assert exact_env.simulator_settings() == {"physics": "exact", "matmul_precision": "highest"}
    assert (exact_env.mj_model.opt.integrator, exact_env.mj_model.opt.iterations) == (
        mujoco.mjtIntegrator.mjINT_RK4, 100)
    assert (fast_env.mj_model.opt.integrator, fast_env.mj_model.opt.iterations) == (
        mujoco.mjtIntegrator.mjINT_EULER, 4)
    assert data_stage_hash(fast_env, fast.sac, fast.data) != data_stage_hash(
        exact_env, exact.sac, exact.data)
    assert exact.to_dict()["sim"] == {"physics": "exact", "matmul_precision": "highest"}


@pytest.mark.parametrize("env, fields, message", [
    ("point_robot", {"physics": "exact"},
     "sim.physics must be 'fast': point_robot has no simulator to set"),
    ("hopper_param", {"physics": "rk4"}, "sim.physics must be one of fast, exact; got 'rk4'"),
    ("walker_param", {"matmul_precision": "tf32"},
     "sim.matmul_precision must be one of highest, default; got 'tf32'"),
])
def test_a_sim_setting_an_env_lacks_or_does_not_accept_is_refused(env, fields, message):
    with pytest.raises(ConfigError, match=message):
        resolve(env, overrides={"sim": fields})


def test_a_config_saved_before_the_sim_stage_is_the_same_config():
    """Runs saved before `sim` existed have no such key; at its defaults a config is that one
    (resume and the sweep's reuse compare saved configs), and not at other physics."""
    saved = json.loads(json.dumps(resolve("hopper_param", "paper").to_dict()))
    saved.pop("sim")
    assert resolve("hopper_param", "paper").made(saved)
    assert not resolve("hopper_param", "paper",
                       overrides={"sim": {"physics": "exact"}}).made(saved)


def test_a_field_marked_hash_omits_default_keeps_the_hashes_at_its_default():
    """data.medium_checkpoint_steps came after datasets were saved under hashes without it: at
    its default (none: the normalised rule) the hash is that of the config without the field,
    so they stay valid; a list of steps is another config."""
    data = resolve("cheetah_vel", "default").data
    assert data.medium_checkpoint_steps == ()
    without = {k: v for k, v in dataclasses.asdict(data).items()
               if k != "medium_checkpoint_steps"}
    assert stage_hash(data) == stage_hash(without)
    fixed = dataclasses.replace(data, medium_checkpoint_steps=(60000,))
    assert stage_hash(fixed) != stage_hash(data)
    per_task = dataclasses.replace(data, medium_checkpoint_steps=(60000,) * 50)
    assert len({stage_hash(per_task), stage_hash(fixed), stage_hash(data)}) == 3