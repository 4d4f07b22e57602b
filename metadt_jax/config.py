"""Typed, frozen configs, one per stage, and per-env presets from the paper's tables.

`resolve(env, preset, **choices)` gives the RunConfig of a run; `validate` checks every value
range and raises ConfigError naming the field and what is accepted. Configs are dumped beside
every run's outputs (`to_dict`) and hashed (`stage_hash`) to decide whether a saved stage output
can be reused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Dict, Optional, Tuple

from envs.registry import Registry, UnknownNameError
from metadt_jax.baselines.config import (CORROConfig, CSROConfig, TDConfig, TD_ALGOS,
                                         baseline_presets, resolve_stages, validate_stages)
from metadt_jax.checks import (as_field_value, check, check_choice, check_field_types,
                               check_positive, check_positive_ints)
from metadt_jax.errors import ConfigError
from metadt_jax.presets import preset_stage_fields


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Per-task SAC (paper Table 4)."""
    total_steps: int = 2000
    warmup_steps: int = 100        # uniform-random actions before the first update
    save_every: int = 40           # checkpoint frequency (env steps per task)
    # Envs per task stepped in lock step, and gradient updates after each step of them
    # (paper: 1 and 1). total_steps counts env steps per task over all its envs.
    envs_per_task: int = 1
    updates_per_iteration: int = 1
    hidden: int = 128
    batch_size: int = 256
    lr: float = 3e-4
    tau: float = 0.005
    gamma: float = 0.99
    alpha: float = 0.2             # fixed entropy coefficient
    score_episodes: int = 10       # episodes scoring each checkpoint
    random_episodes: int = 100     # episodes scoring the uniform-random policy (R_random)


ROLLOUT_ACTIONS = ("stochastic", "deterministic")

# A field with this metadata key set is left out of `stage_hash` while it holds its default, so
# that adding it (its default reproducing what the code did before) keeps the hashes, and so the
# saved outputs, of every existing config.
HASH_OMITS_DEFAULT = "hash_omits_default"


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    episodes_per_task: int = 100
    # The Medium rule. With `medium_checkpoint_steps` empty: per task, the checkpoint whose
    # normalised return (R - R_random) / (R_expert - R_random) is nearest the middle of
    # [medium_low, medium_high], in range first (the paper's "one-third to one-half score of an
    # expert policy", App. B; low = high asks for that one normalised score). Otherwise the
    # checkpoint at these env steps: one step for every task, or one per task (task ids
    # 0..n-1), as the original's get_datasets.py fixes them per env (the paper presets).
    medium_low: float = 1 / 3
    medium_high: float = 1 / 2
    medium_checkpoint_steps: Tuple[int, ...] = dataclasses.field(
        default=(), metadata={HASH_OMITS_DEFAULT: True})
    mixed_expert_fraction: float = 0.3
    # How the dataset rollouts and the checkpoint scores act: "stochastic" samples the SAC
    # policy (the original's Point-Robot data), "deterministic" takes its mode tanh(mean) (the
    # original's MuJoCo and Meta-World data, and their presets here; with the fixed entropy
    # ratio 0.2 of Table 4, sampling costs Cheetah-Vel experts ~30 return).
    rollout_actions: str = "stochastic"
    seed: int = 0                  # seed of SAC and of the rollouts


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Context-aware world model (paper Sec. 4.1, App. D)."""
    context_horizon: int = 4       # h
    input_embed_dim: int = 16      # Linear -> 16 per input of the context encoder
    gru_hidden: int = 128
    latent_dim: int = 16           # dim of z
    decoder_hidden: int = 128
    decoder_layers: int = 2
    decoders: str = "both"         # paper: both; original: one per env ("reward"|"transition")
    reward_uses_next_state: bool = True   # App. D and original: R(s, a, s', z)
    # Standardise states and rewards inside the model with training-task statistics (the
    # paper does not say; the original feeds raw values: False).
    normalize: bool = True
    lr: float = 1e-3
    batch_size: int = 128
    steps: int = 20000
    grad_clip: float = 1.0
    valid_every: int = 1000        # model selection on held-out episodes of TRAINING tasks
    valid_fraction: float = 0.1


@dataclasses.dataclass(frozen=True)
class MetaDTConfig:
    """Causal transformer and its training (paper Sec. 4.3, App. D, Table 6)."""
    seq_len: int = 8               # K
    prompt_len: int = 3            # k
    n_layers: int = 3
    n_heads: int = 1
    d_model: int = 128
    mlp_dim: int = 512
    dropout: float = 0.1
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 10000
    grad_clip: float = 0.25
    batch_size: int = 128
    steps: int = 100000
    use_context: bool = True       # z tokens from the frozen context encoder
    use_prompt: bool = True        # 3-token-per-step prompt prefix
    z_layout: str = "token"        # paper: own z token (3k + 4K tokens); original: "fused"
    prompt_selection: str = "argmax"   # paper: argmax; original: "proportional"; "random" = w/o_com
    demo_trajectories: int = 5     # top-return trajectories per training task form D_demo
    # Where test-time prompts come from: the agent's own episodes (Meta-DT, Alg. 4) or the
    # test task's expert demonstrations (Prompt-DT's protocol; few-shot only).
    prompt_source: str = "own_rollouts"
    # The return slot of each step: return-to-go (DT) or Generalized DT's normalised histogram
    # of future rewards over `histogram_bins` bins of the training-task reward range.
    return_token: str = "rtg"
    histogram_bins: int = 30
    prompt_dropout: float = 0.2    # fraction of training samples without prompt (for zero-shot)
    no_prompt_steps: int = 0       # original: the first 20k steps train without a prompt
    compute_dtype: str = "float32"  # "bfloat16": mixed-precision blocks (float32 params)
    log_every: int = 1000


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    zero_shot_episodes: int = 5    # independent episodes per test task
    few_shot_episodes: int = 5     # sequential episodes per test task (first one has no prompt)
    # Few-shot D_demo (Alg. 4): each step's prompt trajectory is drawn from the agent's
    # `prompt_top_episodes` highest-return finished episodes in the task, as training draws
    # it from the data's top few (Alg. 2 line 2) and the original's evaluation from its top 3
    # (train_meta_dt.py:411); 0 = every finished episode (the paper's pseudo-code).
    prompt_top_episodes: int = 1
    target_return: str = "train_task_best_mean"   # G*, from training tasks only
    train_tasks_evaluated: int = 5  # training tasks also evaluated (train_return_mean)
    eval_every: int = 0            # test return (both modes) every N training steps; 0 = end only


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """Which of the benchmark's training tasks the models learn from (the paper's study of
    15 / 30 / 45 training tasks); test tasks are always the held-out ones."""
    train_tasks: int = 0           # the first N training tasks; 0 = all


@dataclasses.dataclass(frozen=True)
class RunConfig:
    env: str
    preset: str
    algo: str
    mode: str
    dataset: str
    seed: int
    num_seeds: int
    sac: SACConfig
    data: DatasetConfig
    world_model: WorldModelConfig
    meta_dt: MetaDTConfig
    eval: EvalConfig
    split: SplitConfig = SplitConfig()
    # The TD-based baselines' stages (metadt_jax/baselines): set for --algo corro|csro only.
    td: Optional[TDConfig] = None
    corro: Optional[CORROConfig] = None
    csro: Optional[CSROConfig] = None

    def to_dict(self) -> Dict[str, Any]:
        """Every stage; the baseline stages only where set (DT-family dicts are unchanged)."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if not (k in BASELINE_STAGES and v is None)}

    def made(self, saved: Dict[str, Any]) -> bool:
        """Whether `saved` (a `to_dict` read back from JSON) is this config, also where it was
        written before a `HASH_OMITS_DEFAULT` field existed and this config holds its default."""
        def identity(config: Dict[str, Any]) -> Dict[str, Any]:
            config = dict(config)
            for name, stage in vars(self).items():
                if dataclasses.is_dataclass(stage) and isinstance(config.get(name), dict):
                    config[name] = _without_omitted_defaults(stage, config[name])
            return config
        return identity(saved) == identity(json.loads(json.dumps(self.to_dict())))


# Fields a stage no longer has, with the value at which a config saved with them meant what
# today's defaults mean (data.medium_checkpoint_step = 0, the normalised rule, became
# data.medium_checkpoint_steps = []): such a saved config is the same config.
_RETIRED_DEFAULTS = {"DatasetConfig": {"medium_checkpoint_step": 0}}


def _without_omitted_defaults(stage, values: Dict[str, Any]) -> Dict[str, Any]:
    """A stage's `values` by field name without its HASH_OMITS_DEFAULT fields at their default
    (and without retired fields at their old default)."""
    omitted = {f.name: f.default for f in dataclasses.fields(stage)
               if f.metadata.get(HASH_OMITS_DEFAULT)}
    omitted.update(_RETIRED_DEFAULTS.get(type(stage).__name__, {}))
    return {k: v for k, v in values.items()
            if not (k in omitted and _json_equal(v, omitted[k]))}


def _json_equal(a: Any, b: Any) -> bool:
    """Equal as JSON values (a tuple default and the list it is read back as are equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


BASELINE_STAGES = ("td", "corro", "csro")
MODES = ("zero_shot", "few_shot")
DATASETS = ("medium", "expert", "mixed")
CHOICES = {
    "decoders": ("both", "reward", "transition"),
    "z_layout": ("token", "fused"),
    "prompt_selection": ("argmax", "proportional", "random"),
    "prompt_source": ("own_rollouts", "expert_demos"),
    "return_token": ("rtg", "histogram"),
    "compute_dtype": ("float32", "bfloat16"),
    "target_return": ("train_task_best_mean", "train_task_best_max"),
}

# Algorithms are configs of one backbone: each entry maps a MetaDTConfig to its variant.
ALGOS = Registry("algo")
ALGOS.register("meta_dt", lambda c: c)
ALGOS.register("dt", lambda c: dataclasses.replace(c, use_context=False, use_prompt=False))
ALGOS.register("prompt_dt", lambda c: dataclasses.replace(
    c, use_context=False, use_prompt=True, prompt_selection="random",
    prompt_source="expert_demos"))
ALGOS.register("generalized_dt", lambda c: dataclasses.replace(
    c, use_context=False, use_prompt=False, return_token="histogram"))
ALGOS.register("wo_context", lambda c: dataclasses.replace(c, use_context=False))
ALGOS.register("wo_com", lambda c: dataclasses.replace(c, prompt_selection="random"))
ALGOS.register("wo_prompt", lambda c: dataclasses.replace(c, use_prompt=False))
# The TD-based baselines (CORRO, CSRO) have their own stages: metadt_jax/baselines, TD_ALGOS.


def algo_names() -> list:
    """Every algorithm --algo accepts: the DT family (ALGOS) and the TD baselines."""
    return sorted(ALGOS.names() + TD_ALGOS.names())


def check_algo(algo: str) -> str:
    if algo not in ALGOS and algo not in TD_ALGOS:
        raise UnknownNameError(f"unknown algo {algo!r}; valid algos: {', '.join(algo_names())}")
    return algo

# Presets: per env, stage -> field overrides. "paper" follows the paper's Tables 4 and 6; the
# default fits a 2-core CPU in minutes; "smoke" runs the whole pipeline in seconds. A key
# "stage@expert" holds values for the Expert data only (metadt_jax.presets): Table 6 trains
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


# The original's dataset rollouts (get_datasets.py) act on the SAC policy's mode tanh(mean) on
# the MuJoCo and Meta-World envs and sample it on Point-Robot only; the paper says neither, and
# its figures come from those data. Every preset of an env generates its data the same way.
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
# such data. Our SAC makes one update per env step as the original's does, so a step count
# names the same training budget; measured on Cheetah-Vel (README, deviations): the 60k
# checkpoints score 0.70 on the random-to-expert scale of our runs (the 1/3-1/2 rule: 0.43),
# and Meta-DT trained on them reaches the paper's figure. `datasets-only` reports the
# normalised score the rule gives on every env; `--set data.medium_checkpoint_steps=[]` is the
# paper's rule, and a new rule re-rolls the datasets from the kept SAC checkpoints.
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
                    other_dt_steps: int, medium_steps: Tuple[int, ...]
                    ) -> Dict[str, Dict[str, dict]]:
    """MuJoCo envs: paper = Tables 4 and 6 (Meta-DT lr and steps for Medium, and for Expert
    and Mixed) and the original's Medium checkpoints; default = a few CPU minutes (weak data,
    for trying the pipeline; the paper's Medium rule); smoke = seconds plus MJX compile time."""
    other_data = dict(lr=other_lr, steps=other_dt_steps)
    return {
        "paper": {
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
        },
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


# (SAC warm-up steps, Meta-DT learning rate and steps on Medium, the same on Expert and
# Mixed): paper Tables 4 and 6.
for _env, _args in {"cheetah_vel": (2000, 5e-5, 100000, 5e-5, 200000),
                    "cheetah_dir": (10000, 6e-6, 100000, 5e-5, 300000),
                    "ant_dir": (2000, 5e-5, 500000, 5e-5, 500000),
                    "ant_dir_ood": (2000, 5e-5, 500000, 5e-5, 500000),
                    "hopper_param": (10000, 5e-5, 100000, 5e-5, 100000),
                    "walker_param": (2000, 5e-5, 100000, 5e-5, 100000)}.items():
    _ENV_PRESETS[_env] = _mujoco_presets(*_args, ORIGINAL_MEDIUM_STEPS[_env])


def _metaworld_presets(lr: float, medium_steps: Tuple[int, ...]) -> Dict[str, Dict[str, dict]]:
    """Meta-World: paper = Tables 4 and 7 (Medium, 300 trajectories per task; the original's
    Medium checkpoints where its code has them, Reach, else the paper's rule); default and
    smoke shrink everything for a CPU (each step is a host call into a CPU simulator)."""
    return {
        "paper": {
            "sac": dict(total_steps=200000, warmup_steps=5000, save_every=1000),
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
    """preset name -> stage -> fields of the DT-family stages on `env`."""
    if env not in _ENV_PRESETS:
        raise ConfigError(f"env {env!r} has no presets yet; envs with presets: "
                          f"{', '.join(sorted(_ENV_PRESETS))}")
    return _ENV_PRESETS[env]


def resolve(env: str, preset: str = "default", *, algo: str = "meta_dt", mode: str = "zero_shot",
            dataset: str = "medium", seed: int = 0, num_seeds: int = 1,
            overrides: Dict[str, Dict[str, Any]] | None = None) -> RunConfig:
    """The RunConfig for one run; raises UnknownNameError / ConfigError on bad input."""
    from envs import ENVS
    ENVS.check(env)
    PRESETS.check(preset)
    check_algo(algo)
    check_choice("mode", mode, MODES)
    check_choice("dataset", dataset, DATASETS)
    # The DT-family and the TD-baseline presets name disjoint stages: one merge serves both.
    preset_fields = {**env_presets(env)[preset], **baseline_presets(env)[preset]}
    stage_overrides = preset_stage_fields(preset_fields, (dataset, algo))
    for stage, fields in (overrides or {}).items():
        stage_overrides.setdefault(stage, {}).update(fields)
    baseline_stages = resolve_stages(algo, stage_overrides)
    stages = {}
    for stage, cls in (("sac", SACConfig), ("data", DatasetConfig),
                       ("world_model", WorldModelConfig), ("meta_dt", MetaDTConfig),
                       ("eval", EvalConfig), ("split", SplitConfig)):
        fields = stage_overrides.pop(stage, {})
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(fields) - set(known)
        if unknown:
            raise ConfigError(f"unknown {stage} field(s) {sorted(unknown)}; valid: "
                              f"{', '.join(known)}")
        stages[stage] = cls(**{k: as_field_value(known[k], v) for k, v in fields.items()})
    if stage_overrides:
        raise ConfigError(f"unknown config stage(s) {sorted(stage_overrides)}; valid: "
                          "sac, data, world_model, meta_dt, eval, split, td, corro, csro")
    if algo in ALGOS:
        stages["meta_dt"] = ALGOS.get(algo)(stages["meta_dt"])
    cfg = RunConfig(env=env, preset=preset, algo=algo, mode=mode, dataset=dataset, seed=seed,
                    num_seeds=num_seeds, **stages, **baseline_stages)
    validate(cfg)
    return cfg


def validate(cfg: RunConfig) -> None:
    s, d, w, m, e = cfg.sac, cfg.data, cfg.world_model, cfg.meta_dt, cfg.eval
    for name, stage in vars(cfg).items():
        if dataclasses.is_dataclass(stage):
            check_field_types(name, stage)
    check(cfg.seed >= 0, "seed", "an integer >= 0", cfg.seed)
    check(cfg.num_seeds >= 1, "num_seeds", "an integer >= 1", cfg.num_seeds)
    check_positive_ints(("sac.total_steps", s.total_steps), ("sac.save_every", s.save_every),
                        ("sac.hidden", s.hidden), ("sac.batch_size", s.batch_size),
                        ("sac.envs_per_task", s.envs_per_task),
                        ("sac.updates_per_iteration", s.updates_per_iteration),
                        ("sac.score_episodes", s.score_episodes),
                        ("sac.random_episodes", s.random_episodes),
                        ("data.episodes_per_task", d.episodes_per_task),
                        ("world_model.steps", w.steps), ("world_model.batch_size", w.batch_size),
                        ("world_model.valid_every", w.valid_every),
                        ("world_model.gru_hidden", w.gru_hidden),
                        ("world_model.input_embed_dim", w.input_embed_dim),
                        ("world_model.decoder_hidden", w.decoder_hidden),
                        ("world_model.latent_dim", w.latent_dim),
                        ("meta_dt.steps", m.steps), ("meta_dt.batch_size", m.batch_size),
                        ("meta_dt.n_layers", m.n_layers), ("meta_dt.d_model", m.d_model),
                        ("meta_dt.n_heads", m.n_heads), ("meta_dt.mlp_dim", m.mlp_dim),
                        ("meta_dt.log_every", m.log_every),
                        ("meta_dt.demo_trajectories", m.demo_trajectories),
                        ("eval.zero_shot_episodes", e.zero_shot_episodes),
                        ("eval.few_shot_episodes", e.few_shot_episodes),
                        ("eval.train_tasks_evaluated", e.train_tasks_evaluated))
    check(e.prompt_top_episodes >= 0, "eval.prompt_top_episodes",
          "an integer >= 0 (0 = every finished episode)", e.prompt_top_episodes)
    check(0 <= s.warmup_steps < s.total_steps, "sac.warmup_steps",
          "in [0, sac.total_steps)", s.warmup_steps)
    check(s.total_steps % s.save_every == 0, "sac.total_steps",
          "a multiple of sac.save_every", s.total_steps)
    from envs import ENVS
    from metadt_jax.collect.sac import checkpoint_layout
    env_class = ENVS.get(cfg.env)
    horizon = env_class.episode_len
    try:
        checkpoint_layout(s, horizon)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    round_steps = s.envs_per_task * horizon
    check(s.total_steps % round_steps == 0, "sac.total_steps",
          f"a multiple of sac.envs_per_task x the episode length (= {round_steps})",
          s.total_steps)
    check(0 < d.medium_low <= d.medium_high < 1, "data.medium_low/medium_high",
          "0 < low <= high < 1", (d.medium_low, d.medium_high))
    n_tasks = env_class.n_train_tasks + env_class.n_test_tasks
    check(len(d.medium_checkpoint_steps) in (0, 1, n_tasks), "data.medium_checkpoint_steps",
          f"[] (the normalised-return rule), one step for every task or one per task "
          f"({n_tasks} steps)", list(d.medium_checkpoint_steps))
    check(all(n % s.save_every == 0 and 0 < n <= s.total_steps
              for n in d.medium_checkpoint_steps), "data.medium_checkpoint_steps",
          f"multiples of sac.save_every ({s.save_every}) up to sac.total_steps "
          f"({s.total_steps})", list(d.medium_checkpoint_steps))
    check(0 <= d.mixed_expert_fraction <= 1, "data.mixed_expert_fraction", "in [0, 1]",
          d.mixed_expert_fraction)
    check_choice("data.rollout_actions", d.rollout_actions, ROLLOUT_ACTIONS)
    check(w.decoder_layers >= 0, "world_model.decoder_layers",
          "an integer >= 0 (0 = a linear decoder)", w.decoder_layers)
    check(w.context_horizon >= 1, "world_model.context_horizon (h)", "an integer >= 1",
          w.context_horizon)
    check(w.steps % w.valid_every == 0, "world_model.steps",
          "a multiple of world_model.valid_every", w.steps)
    check(0 < w.valid_fraction < 1, "world_model.valid_fraction", "in (0, 1)", w.valid_fraction)
    check(m.seq_len >= 1, "meta_dt.seq_len (K)", "an integer >= 1", m.seq_len)
    check(1 <= m.prompt_len <= m.seq_len, "meta_dt.prompt_len (k)",
          "an integer in [1, K]", m.prompt_len)
    check(m.d_model % m.n_heads == 0, "meta_dt.n_heads", "a divisor of d_model", m.n_heads)
    check(0 <= m.dropout < 1, "meta_dt.dropout", "in [0, 1)", m.dropout)
    check(0 <= m.prompt_dropout <= 1, "meta_dt.prompt_dropout", "in [0, 1]", m.prompt_dropout)
    check(m.steps % m.log_every == 0, "meta_dt.steps", "a multiple of meta_dt.log_every",
          m.steps)
    if cfg.td is not None:
        validate_stages(cfg)   # TD baselines: their own steps bound eval.eval_every
    else:
        check(e.eval_every >= 0 and (e.eval_every == 0 or (e.eval_every % m.log_every == 0 and
              m.steps % e.eval_every == 0)),
              "eval.eval_every", "0 or a multiple of meta_dt.log_every dividing meta_dt.steps",
              e.eval_every)
    check(0 <= m.warmup_steps, "meta_dt.warmup_steps", "an integer >= 0", m.warmup_steps)
    check(0 <= m.no_prompt_steps <= m.steps, "meta_dt.no_prompt_steps", "in [0, steps]",
          m.no_prompt_steps)
    n_train = env_class.n_train_tasks
    check(0 <= cfg.split.train_tasks <= n_train, "split.train_tasks",
          f"in [0, {n_train}] (0 = all training tasks)", cfg.split.train_tasks)
    check_positive(("sac.lr", s.lr), ("world_model.lr", w.lr), ("meta_dt.lr", m.lr),
                   ("sac.alpha", s.alpha), ("world_model.grad_clip", w.grad_clip),
                   ("meta_dt.grad_clip", m.grad_clip))
    check(0 <= s.gamma < 1, "sac.gamma", "in [0, 1)", s.gamma)
    check(0 < s.tau <= 1, "sac.tau", "in (0, 1]", s.tau)
    check(m.weight_decay >= 0, "meta_dt.weight_decay", ">= 0", m.weight_decay)
    check_choice("world_model.decoders", w.decoders, CHOICES["decoders"])
    check_choice("meta_dt.z_layout", m.z_layout, CHOICES["z_layout"])
    check_choice("meta_dt.prompt_selection", m.prompt_selection, CHOICES["prompt_selection"])
    check_choice("meta_dt.prompt_source", m.prompt_source, CHOICES["prompt_source"])
    check_choice("meta_dt.return_token", m.return_token, CHOICES["return_token"])
    check_choice("meta_dt.compute_dtype", m.compute_dtype, CHOICES["compute_dtype"])
    check(m.histogram_bins >= 2, "meta_dt.histogram_bins", "an integer >= 2", m.histogram_bins)
    check_choice("eval.target_return", e.target_return, CHOICES["target_return"])


def stage_hash(*parts: Any) -> str:
    """Short content hash of config pieces: a saved stage output is reused only on equal hash."""
    blob = json.dumps([_without_omitted_defaults(p, dataclasses.asdict(p))
                       if dataclasses.is_dataclass(p) else p for p in parts],
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]
