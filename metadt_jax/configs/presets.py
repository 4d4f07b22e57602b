"""Per-env presets of the stages every run carries, from the paper's tables ("paper"), sized
for a 2-core CPU ("default") or for seconds ("smoke"), and how a preset's stage keys apply to
one run.

A preset maps stage -> field values. A key "stage@qualifier" holds values for the runs whose
dataset type or algorithm is that qualifier only (paper Table 6 trains Meta-DT longer on the
Expert and Mixed data; CORRO and CSRO's originals use other critic steps and discounts). An
algorithm's own stages have their presets beside it (`configs.algorithms`)."""
from __future__ import annotations

from typing import Any, Dict, Iterable, Tuple

from envs.registry import Registry
from metadt_jax.core.errors import ConfigError


def preset_stage_fields(preset: Dict[str, Dict[str, Any]],
                        qualifiers: Iterable[str]) -> Dict[str, Dict[str, Any]]:
    """stage -> fields of one run: the plain "stage" key's values, updated by those of every
    "stage@q" key whose q is one of the run's `qualifiers` (e.g. its dataset and algorithm)."""
    qualifiers = set(qualifiers)
    fields: Dict[str, Dict[str, Any]] = {k: dict(v) for k, v in preset.items() if "@" not in k}
    for key, values in preset.items():
        stage, _, only_for = key.partition("@")
        if only_for in qualifiers:
            fields.setdefault(stage, {}).update(values)
    return fields


def preset_qualifiers(preset: Dict[str, Dict[str, Any]]) -> set:
    """The qualifiers a preset's keys name ({"expert", "corro", ...}), for checking them."""
    return {key.partition("@")[2] for key in preset if "@" in key}


# Presets: per env, stage -> field overrides. "paper" follows the paper's Tables 4 and 6; the
# default fits a 2-core CPU in minutes; "smoke" runs the whole pipeline in seconds. A key
# "stage@expert" holds values for the Expert data only (`preset_stage_fields`): Table 6 trains
# Meta-DT longer, and on Cheetah-Dir with another learning rate, on the Expert and Mixed data.
PRESETS = Registry("preset")
_ENV_PRESETS: Dict[str, Dict[str, Dict[str, Dict[str, Any]]]] = {
    "point_robot": {
        "paper": {
            "sac": dict(total_steps=2000, warmup_steps=100, save_every=40),
            "world_model": dict(steps=50000, valid_every=2500),
            "meta_dt": dict(seq_len=8, prompt_len=3, lr=1e-4, steps=100000),
            "meta_dt@expert": dict(steps=300000),
            "meta_dt@mixed": dict(steps=300000),
        },
        "default": {
            "sac": dict(total_steps=2000, warmup_steps=100, save_every=40, hidden=64,
                        batch_size=64),
            "world_model": dict(steps=4000, valid_every=500, batch_size=512, lr=3e-3),
            "meta_dt": dict(seq_len=8, prompt_len=3, lr=3e-4, steps=5000, warmup_steps=1000,
                            d_model=64, mlp_dim=256, batch_size=64, log_every=250),
        },
        "smoke": {
            "sac": dict(total_steps=400, warmup_steps=100, save_every=40, hidden=32,
                        batch_size=32, score_episodes=2),
            "data": dict(episodes_per_task=10),
            "world_model": dict(steps=200, valid_every=100, gru_hidden=32, decoder_hidden=32,
                                batch_size=32),
            "meta_dt": dict(seq_len=4, prompt_len=2, steps=100, warmup_steps=10, d_model=32,
                            mlp_dim=64, n_layers=1, batch_size=32, log_every=50),
            "eval": dict(zero_shot_episodes=2, few_shot_episodes=2, train_tasks_evaluated=2),
        },
    },
}


# Dataset rollouts act on the SAC policy's mode tanh(mean) on the MuJoCo and Meta-World envs
# and sample it on Point-Robot, as the original's first commit does (a047a85,
# get_datasets.py:132,147); its released code samples on every env (d568100, :145), and the
# paper says neither. Kept because measured: Cheetah-Vel Meta-DT -213.7 on mode data against
# -269.6 on sampled data (README, deviations). Every preset of an env acts the same way.
_MODE_ACTIONS = dict(rollout_actions="deterministic")

# Shared by the MuJoCo and Meta-World presets (K = 20, k = 5 as in the paper, small width).
_CPU_TRANSFORMER = dict(seq_len=20, prompt_len=5, lr=3e-4, steps=1000, warmup_steps=200,
                        d_model=64, mlp_dim=256, batch_size=32, log_every=250)
_SMOKE_LEARNERS = {
    "world_model": dict(steps=100, valid_every=50, gru_hidden=32, decoder_hidden=32,
                        batch_size=32),
    "meta_dt": dict(seq_len=4, prompt_len=2, steps=50, warmup_steps=10, d_model=32, mlp_dim=64,
                    n_layers=1, batch_size=16, log_every=25),
    "eval": dict(zero_shot_episodes=1, few_shot_episodes=2, train_tasks_evaluated=1),
}


# The original's Medium checkpoints, in env steps (NJU-RL/Meta-DT d568100, get_datasets.py):
# the checkpoint of every task, or of each task id in turn, its data were rolled out of. The
# paper presets take these, not the paper's 1/3-1/2 rule: the paper's figures were made on
# such data. Both SACs make one update per env step, but the original's keeps a 10k-transition
# FIFO buffer and one env, ours the full buffer and 50 envs per task in lock step, so a step
# count does not name the same policy. Where that was measured, the preset takes a normalised
# score instead (Cheetah-Vel: MEASURED_MEDIUM_RULE below). `datasets-only` reports the
# normalised score the rule gives on every env; `--set data.medium_checkpoint_steps=[]` is the
# paper's rule on the other envs, and a new rule re-rolls the datasets from the kept SAC
# checkpoints.
ORIGINAL_MEDIUM_STEPS = {
    "cheetah_vel": (60000,),                          # :95, every task
    # :97, by direction (our tasks alternate +1, -1 as the original's do). That line loads the
    # Cheetah-Vel config (:48), so the released Cheetah-Dir data were not made by it verbatim.
    "cheetah_dir": (80000, 40000, 80000, 40000),
    "ant_dir": (                                      # :99-105, per task id
        120000, 130000, 110000, 130000, 160000, 140000, 140000, 130000, 120000, 120000,
        100000, 100000, 120000, 120000, 120000, 100000, 110000, 110000, 120000, 110000,
        110000, 120000, 130000, 130000, 130000, 120000, 110000, 110000, 120000, 140000,
        120000, 120000, 120000, 140000, 100000, 130000, 110000, 120000, 130000, 130000,
        110000, 130000, 150000, 110000, 140000, 110000, 120000, 130000, 120000, 120000),
    "hopper_param": (                                 # :107-113, per task id
        60000, 70000, 70000, 70000, 40000, 50000, 60000, 80000, 110000, 80000,
        180000, 150000, 80000, 60000, 60000, 130000, 60000, 50000, 70000, 150000,
        200000, 100000, 130000, 150000, 70000, 100000, 50000, 100000, 100000, 150000,
        60000, 70000, 100000, 50000, 70000, 40000, 60000, 60000, 80000, 60000,
        110000, 50000, 70000, 80000, 70000, 100000, 100000, 70000, 250000, 70000),
    "walker_param": (                                 # :115-121, per task id
        220000, 220000, 200000, 240000, 240000, 140000, 160000, 200000, 240000, 200000,
        140000, 260000, 120000, 240000, 200000, 160000, 160000, 160000, 200000, 140000,
        300000, 240000, 200000, 240000, 200000, 180000, 180000, 200000, 240000, 200000,
        160000, 220000, 180000, 200000, 240000, 260000, 200000, 170000, 240000, 320000,
        160000, 200000, 240000, 260000, 200000, 160000, 160000, 140000, 240000, 220000),
    "reach": (                                        # :123-126, per task id
        23000, 23000, 8000, 23000, 35000, 12000, 6000, 13000, 11000, 10000,
        8000, 14000, 7000, 11000, 10000, 10000, 21000, 6000, 36000, 17000),
}
# The OOD split has no list of its own: Ant-Dir's (same env and SAC), by task id.
ORIGINAL_MEDIUM_STEPS["ant_dir_ood"] = ORIGINAL_MEDIUM_STEPS["ant_dir"]


def _mujoco_presets(sac_warmup: int, lr: float, dt_steps: int, other_lr: float,
                    other_dt_steps: int, medium_steps: Tuple[int, ...],
                    measured: Dict[str, Dict[str, Any]]) -> Dict[str, Dict[str, dict]]:
    """MuJoCo envs: paper = Tables 4 and 6 (Meta-DT lr and steps for Medium, and for Expert
    and Mixed), the original's Medium checkpoints and the env's `measured` choices (stage or
    "stage@qualifier" -> fields: how prompt windows are chosen, G*; each updates that key's
    fields); default = a few CPU minutes (weak data, for trying the pipeline; the paper's
    Medium rule); smoke = seconds plus MJX compile time."""
    other_data = dict(lr=other_lr, steps=other_dt_steps)
    paper = {
        # Table 4's steps and warm-up per task; 50 envs per task in lock step with 50
        # updates after each step of them: one update per env step, as in the paper
        # (README: SAC schedule; half of that left the Cheetah-Vel 2.75 m/s expert at
        # -107.7 instead of -97.4). Checkpoints every 2k steps, not Table 4's 10k: in an
        # H100 Cheetah-Vel run at 10k, the Medium range fell between checkpoints on many
        # tasks (17 of 50 took the first checkpoint).
        "sac": dict(total_steps=500000, warmup_steps=sac_warmup, save_every=2000,
                    envs_per_task=50, updates_per_iteration=50),
        "data": dict(medium_checkpoint_steps=medium_steps, **_MODE_ACTIONS),
        "world_model": dict(steps=50000, valid_every=2500),
        # Mixed precision (float32 parameters, softmax and residual stream): these runs are
        # for the GPU, where it trains 1.2x (one seed) to 1.5x (five) faster than float32.
        "meta_dt": dict(seq_len=20, prompt_len=5, lr=lr, steps=dt_steps,
                        compute_dtype="bfloat16"),
        "meta_dt@expert": other_data,
        "meta_dt@mixed": other_data,
    }
    for key, fields in measured.items():
        paper[key] = {**paper.get(key, {}), **fields}
    return {
        "paper": paper,
        "default": {
            "sac": dict(total_steps=4000, warmup_steps=1000, save_every=400, hidden=64,
                        batch_size=64, score_episodes=2, random_episodes=4),
            "data": dict(episodes_per_task=10, **_MODE_ACTIONS),
            "world_model": dict(steps=2000, valid_every=500, batch_size=256),
            "meta_dt": _CPU_TRANSFORMER,
            "eval": dict(zero_shot_episodes=2, few_shot_episodes=3, train_tasks_evaluated=2),
        },
        "smoke": {
            "sac": dict(total_steps=400, warmup_steps=200, save_every=200, hidden=32,
                        batch_size=32, score_episodes=1, random_episodes=1),
            "data": dict(episodes_per_task=4, **_MODE_ACTIONS),
            **_SMOKE_LEARNERS,
        },
    }


# The original's prompt windows (meta_dt/dataset.py:148, train_meta_dt.py:418-419): drawn with
# probability proportional to the world model's error, among the windows that start at the
# context horizon h = 4 or later. Eq. 4 (argmax over every window; the config's default) picks
# start-up windows for most demos, whose z comes from a zero-padded context. Measured on
# Cheetah-Vel, Medium, 5 seeds, one SAC run's data (experiments/results/
# cheetah_vel_prompt_rule_h200): few-shot -135.67 +- 8.87 against argmax's -159.86 +- 6.47,
# zero-shot -136.93 +- 4.79 against -133.57 +- 2.08. Envs not measured keep Eq. 4.
ORIGINAL_PROMPT_RULE = dict(prompt_selection="proportional", prompt_min_start=4)
# G* per step for the algorithms that infer z (Meta-DT and the ablations that keep its
# context, so that Table 5's gaps hold no G* effect): the larger of the training tasks' mean
# best return and the best return of the training task nearest in z. Measured on Cheetah-Vel,
# Medium, 5 seeds, the same models (experiments/results/cheetah_vel_full_table_h200): zero-shot
# -136.49 +- 3.60 against the mean's -159.18 +- 9.95, few-shot -145.20 +- 9.36 against
# -168.10 +- 11.43 (paired +22.7 +- 9.7 and +22.9 +- 12.0). Envs not measured keep the mean.
LATENT_G_STAR = {f"eval@{algo}": dict(target_return="max_mean_nearest_train_task_best")
                 for algo in ("meta_dt", "wo_com", "wo_prompt")}
# Cheetah-Vel's Medium rule: per task, the checkpoint whose normalised return is nearest 0.8
# (in place of the original's 60k on every task). Measured on one H100 SAC run, 5 seeds, the
# same checkpoints re-rolled (experiments/results/cheetah_vel_medium_rule_h100): Meta-DT
# -99.79 +- 1.60 zero-shot and -108.69 +- 5.77 few-shot against the 60k checkpoint's
# -118.80 +- 5.51 and -131.74 +- 8.35 (nearest 0.7: -122.98 +- 2.63, -121.45 +- 1.00). Our 60k
# checkpoints score 0.69 and 0.67 on average in two SAC runs but spread over tasks (that run:
# sd 0.21, 0.10 to 1.07): a step count names no fixed quality under our SAC, a normalised
# score does (sd 0.05 over tasks). Envs not measured keep the original's steps.
MEASURED_MEDIUM_RULE = dict(medium_checkpoint_steps=(), medium_low=0.8, medium_high=0.8)
_PAPER_MEASURED = {"cheetah_vel": {"data": MEASURED_MEDIUM_RULE,
                                   "meta_dt": ORIGINAL_PROMPT_RULE, **LATENT_G_STAR}}

# (SAC warm-up steps, Meta-DT learning rate and steps on Medium, the same on Expert and
# Mixed): paper Tables 4 and 6.
for _env, _args in {"cheetah_vel": (2000, 5e-5, 100000, 5e-5, 200000),
                    "cheetah_dir": (10000, 6e-6, 100000, 5e-5, 300000),
                    "ant_dir": (2000, 5e-5, 500000, 5e-5, 500000),
                    "ant_dir_ood": (2000, 5e-5, 500000, 5e-5, 500000),
                    "hopper_param": (10000, 5e-5, 100000, 5e-5, 100000),
                    "walker_param": (2000, 5e-5, 100000, 5e-5, 100000)}.items():
    _ENV_PRESETS[_env] = _mujoco_presets(*_args, ORIGINAL_MEDIUM_STEPS[_env],
                                         _PAPER_MEASURED.get(_env, {}))


def _metaworld_presets(lr: float, medium_steps: Tuple[int, ...]) -> Dict[str, Dict[str, dict]]:
    """Meta-World: paper = Tables 4 and 7 (Medium, 300 trajectories per task; the original's
    Medium checkpoints where its code has them, Reach, else the paper's rule); default and
    smoke shrink everything for a CPU (each step is a host call into a CPU simulator). The
    paper preset scores every 5th of its 200 checkpoints (and the last): scoring all of them
    would step 200 x 10 episodes x 500 steps per task, five times SAC's 200k env steps."""
    return {
        "paper": {
            "sac": dict(total_steps=200000, warmup_steps=5000, save_every=1000, score_every=5),
            "data": dict(episodes_per_task=300, medium_checkpoint_steps=medium_steps,
                         **_MODE_ACTIONS),
            "world_model": dict(steps=50000, valid_every=2500),
            "meta_dt": dict(seq_len=20, prompt_len=5, lr=lr, steps=500000),
        },
        "default": {
            "sac": dict(total_steps=4000, warmup_steps=1000, save_every=1000, hidden=64,
                        batch_size=64, score_episodes=1, random_episodes=2),
            "data": dict(episodes_per_task=6, **_MODE_ACTIONS),
            "world_model": dict(steps=1000, valid_every=500, batch_size=256),
            "meta_dt": _CPU_TRANSFORMER,
            "eval": dict(zero_shot_episodes=1, few_shot_episodes=2, train_tasks_evaluated=2),
        },
        "smoke": {
            "sac": dict(total_steps=1000, warmup_steps=500, save_every=500, hidden=32,
                        batch_size=32, score_episodes=1, random_episodes=1),
            "data": dict(episodes_per_task=2, **_MODE_ACTIONS),
            **_SMOKE_LEARNERS,
        },
    }


# Meta-DT learning rate per Meta-World env (paper Table 7).
for _env, _lr in {"reach": 1e-7, "sweep": 1e-6, "door_lock": 1e-6}.items():
    _ENV_PRESETS[_env] = _metaworld_presets(_lr, ORIGINAL_MEDIUM_STEPS.get(_env, ()))
for _name in ("paper", "default", "smoke"):
    PRESETS.register(_name, _name)


def env_presets(env: str) -> Dict[str, Dict[str, Dict[str, Any]]]:
    """preset name -> stage -> fields of the shared stages (`configs.SHARED_STAGES`) on `env`."""
    if env not in _ENV_PRESETS:
        raise ConfigError(f"env {env!r} has no presets yet; envs with presets: "
                          f"{', '.join(sorted(_ENV_PRESETS))}")
    return _ENV_PRESETS[env]
