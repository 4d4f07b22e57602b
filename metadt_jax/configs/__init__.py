"""Typed, frozen run configs: `resolve(env, preset, **choices)` gives the RunConfig of a run
from the env's presets (`configs.presets`), the algorithm's own stages and presets
(`configs.algorithms`) and the user's overrides; `validate` checks every value range and raises
ConfigError naming the field and what is accepted. Configs are dumped beside every run's
outputs (`to_dict`) and hashed (`stage_hash`) to decide whether a saved stage output can be
reused."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Dict, Tuple

import envs
from envs import ENVS, MJX_ENVS, Env
from envs.registry import UnknownNameError
from metadt_jax.configs.algorithms import ALGORITHMS, Algorithm, own_stage_classes
from metadt_jax.configs.presets import (MEASURED_MEDIUM_RULE, ORIGINAL_MEDIUM_STEPS, PRESETS,
                                        env_presets, preset_stage_fields)
from metadt_jax.configs.stages import (CHOICES, DATASETS, HASH_OMITS_DEFAULT,
                                       LATENT_TARGET_RETURNS, MODES, ROLLOUT_ACTIONS,
                                       DatasetConfig, EvalConfig, MetaDTConfig, SACConfig,
                                       SimulatorConfig, SplitConfig, WorldModelConfig,
                                       checkpoint_layout)
from metadt_jax.core.checks import (as_field_value, check, check_choice, check_field_types,
                                    check_positive, check_positive_ints)
from metadt_jax.core.errors import ConfigError

# The largest seed (a run's seeds are seed .. seed + num_seeds - 1): JAX's keys take 32 bits.
MAX_SEED = 2 ** 31 - 1
# The stages every run carries, by name; an algorithm may add its own (`Algorithm.stages`).
SHARED_STAGES = {"sac": SACConfig, "data": DatasetConfig, "world_model": WorldModelConfig,
                 "meta_dt": MetaDTConfig, "eval": EvalConfig, "split": SplitConfig,
                 "sim": SimulatorConfig}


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
    sim: SimulatorConfig = SimulatorConfig()
    # The algorithm's own stages as (name, config) pairs, e.g. the TD baselines' `td` and
    # encoder stage; read as attributes (cfg.td).
    own_stages: Tuple[Tuple[str, Any], ...] = ()

    def __getattr__(self, name: str):
        for stage, config in self.__dict__.get("own_stages", ()):
            if stage == name:
                return config
        raise AttributeError(f"this {self.__dict__.get('algo')!r} config has no stage {name!r}")

    def stages(self) -> Dict[str, Any]:
        """Every stage's config by name: the shared ones, then the algorithm's own."""
        return {**{name: getattr(self, name) for name in SHARED_STAGES}, **dict(self.own_stages)}

    def to_dict(self) -> Dict[str, Any]:
        """The run's names and every stage's fields, the algorithm's own stages beside the
        shared ones (a DT-family config's dict has no others)."""
        config = dataclasses.asdict(self)
        config.pop("own_stages")
        config.update({name: dataclasses.asdict(stage) for name, stage in self.own_stages})
        return config

    def made(self, saved: Dict[str, Any]) -> bool:
        """Whether `saved` (a `to_dict` read back from JSON) is this config, also where it was
        written before a `HASH_OMITS_DEFAULT` field existed and this config holds its default."""
        def identity(config: Dict[str, Any]) -> Dict[str, Any]:
            config = dict(config)
            for name, stage in self.stages().items():
                if isinstance(config.get(name), dict):
                    config[name] = _without_omitted_defaults(stage, config[name])
                # A stage at its omitted defaults is a stage saved before it existed.
                if config.get(name) == {}:
                    del config[name]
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


def omitted_defaults() -> Dict[str, Any]:
    """"stage.field" -> default of every HASH_OMITS_DEFAULT field of the shared stages and the
    algorithms' own: what a config saved before such a field existed meant by its absence."""
    stages = {**SHARED_STAGES, **own_stage_classes()}
    return {f"{name}.{f.name}": f.default for name, stage in stages.items()
            for f in dataclasses.fields(stage) if f.metadata.get(HASH_OMITS_DEFAULT)}


def _json_equal(a: Any, b: Any) -> bool:
    """Equal as JSON values (a tuple default and the list it is read back as are equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)




def algo_names() -> list:
    """Every algorithm --algo accepts (`configs.algorithms.ALGORITHMS`)."""
    return ALGORITHMS.names()


def check_algo(algo: str) -> Algorithm:
    """The registered algorithm `algo`; raises UnknownNameError listing the valid names."""
    if algo not in ALGORITHMS:
        raise UnknownNameError(f"unknown algo {algo!r}; valid algos: {', '.join(algo_names())}")
    return ALGORITHMS.get(algo)


def zero_shot_transformer(m: MetaDTConfig, mode: str) -> MetaDTConfig:
    """The transformer a run of `mode` trains: a zero-shot run with
    `zero_shot_model="prompt_free"` trains its own without prompts when the algorithm prompts
    from the agent's own episodes (Meta-DT, w/o_com); otherwise `m` itself."""
    if (mode == "zero_shot" and m.zero_shot_model == "prompt_free" and m.use_prompt
            and m.prompt_source == "own_rollouts"):
        return dataclasses.replace(m, use_prompt=False)
    return m


def resolve(env: str, preset: str = "default", *, algo: str = "meta_dt", mode: str = "zero_shot",
            dataset: str = "medium", seed: int = 0, num_seeds: int = 1,
            overrides: Dict[str, Dict[str, Any]] | None = None) -> RunConfig:
    """The RunConfig for one run; raises UnknownNameError / ConfigError on bad input."""
    ENVS.check(env)
    PRESETS.check(preset)
    algorithm = check_algo(algo)
    check_choice("mode", mode, MODES)
    check_choice("dataset", dataset, DATASETS)
    # The env's presets name the shared stages, the algorithm's its own: one merge serves both.
    preset_fields = {**env_presets(env)[preset], **algorithm.presets(env).get(preset, {})}
    stage_overrides = preset_stage_fields(preset_fields, (dataset, algo))
    for stage, fields in (overrides or {}).items():
        stage_overrides.setdefault(stage, {}).update(fields)
    # Every stage any algorithm has is checked for unknown fields; a run keeps its own ones.
    known_stages = {**SHARED_STAGES, **own_stage_classes()}
    stages = {}
    for stage, cls in known_stages.items():
        fields = stage_overrides.pop(stage, {})
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(fields) - set(known)
        if unknown:
            raise ConfigError(f"unknown {stage} field(s) {sorted(unknown)}; valid: "
                              f"{', '.join(known)}")
        stages[stage] = cls(**{k: as_field_value(known[k], v) for k, v in fields.items()})
    if stage_overrides:
        raise ConfigError(f"unknown config stage(s) {sorted(stage_overrides)}; valid: "
                          f"{', '.join(known_stages)}")
    stages["meta_dt"] = zero_shot_transformer(algorithm.transform(stages["meta_dt"]), mode)
    cfg = RunConfig(env=env, preset=preset, algo=algo, mode=mode, dataset=dataset, seed=seed,
                    num_seeds=num_seeds, **{name: stages[name] for name in SHARED_STAGES},
                    own_stages=tuple((name, stages[name]) for name, _ in algorithm.stages))
    validate(cfg)
    return cfg


def validate(cfg: RunConfig) -> None:
    s, d, w, m, e = cfg.sac, cfg.data, cfg.world_model, cfg.meta_dt, cfg.eval
    for name, stage in cfg.stages().items():
        check_field_types(name, stage)
    check(cfg.num_seeds >= 1, "num_seeds", "an integer >= 1", cfg.num_seeds)
    check(0 <= cfg.seed <= MAX_SEED - cfg.num_seeds + 1, "seed",
          f"an integer in [0, {MAX_SEED - cfg.num_seeds + 1}] (seeds up to {MAX_SEED} with "
          f"num_seeds {cfg.num_seeds})", cfg.seed)
    check_positive_ints(("sac.total_steps", s.total_steps), ("sac.save_every", s.save_every),
                        ("sac.hidden", s.hidden), ("sac.batch_size", s.batch_size),
                        ("sac.envs_per_task", s.envs_per_task),
                        ("sac.updates_per_iteration", s.updates_per_iteration),
                        ("sac.update_unroll", s.update_unroll),
                        ("sac.score_episodes", s.score_episodes),
                        ("sac.score_every", s.score_every),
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
    check(0 <= m.prompt_min_start <= horizon - m.prompt_len, "meta_dt.prompt_min_start",
          f"an integer in [0, episode length - k] (= [0, {horizon - m.prompt_len}])",
          m.prompt_min_start)
    check(m.d_model % m.n_heads == 0, "meta_dt.n_heads", "a divisor of d_model", m.n_heads)
    check(0 <= m.dropout < 1, "meta_dt.dropout", "in [0, 1)", m.dropout)
    check(0 <= m.prompt_dropout <= 1, "meta_dt.prompt_dropout", "in [0, 1]", m.prompt_dropout)
    check(m.steps % m.log_every == 0, "meta_dt.steps", "a multiple of meta_dt.log_every",
          m.steps)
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
    check_choice("meta_dt.zero_shot_model", m.zero_shot_model, CHOICES["zero_shot_model"])
    check_choice("meta_dt.z_layout", m.z_layout, CHOICES["z_layout"])
    check_choice("meta_dt.prompt_selection", m.prompt_selection, CHOICES["prompt_selection"])
    check_choice("meta_dt.prompt_source", m.prompt_source, CHOICES["prompt_source"])
    check_choice("meta_dt.return_token", m.return_token, CHOICES["return_token"])
    check_choice("meta_dt.compute_dtype", m.compute_dtype, CHOICES["compute_dtype"])
    check(m.histogram_bins >= 2, "meta_dt.histogram_bins", "an integer >= 2", m.histogram_bins)
    check_choice("eval.target_return", e.target_return, CHOICES["target_return"])
    check_choice("eval.prompt_draw", e.prompt_draw, CHOICES["prompt_draw"])
    check_choice("eval.prompt_error_span", e.prompt_error_span, CHOICES["prompt_error_span"])
    check(e.target_return not in LATENT_TARGET_RETURNS or m.use_context, "eval.target_return",
          "train_task_best_mean or train_task_best_max without the context encoder "
          f"({' and '.join(LATENT_TARGET_RETURNS)} read z)", e.target_return)
    choices = env_class.simulator_choices
    for field in dataclasses.fields(SimulatorConfig):
        value = getattr(cfg.sim, field.name)
        if field.name in choices:
            check_choice(f"sim.{field.name}", value, choices[field.name])
        else:
            check(value == field.default, f"sim.{field.name}",
                  f"{field.default!r}: {cfg.env} has no simulator to set (only the MJX envs "
                  f"{', '.join(MJX_ENVS)} do)", value)
    # The algorithm's own checks: its stages' ranges, and what bounds eval.eval_every.
    ALGORITHMS.get(cfg.algo).validate(cfg)


def make_env(cfg: RunConfig) -> Env:
    """The run's env, simulated as cfg.sim says where it has a simulator (`validate` has
    checked that an env without one has cfg.sim at its defaults)."""
    choices = ENVS.get(cfg.env).simulator_choices
    return envs.make(cfg.env, **{name: getattr(cfg.sim, name) for name in choices})


def stage_hash(*parts: Any) -> str:
    """Short content hash of config pieces: a saved stage output is reused only on equal hash."""
    blob = json.dumps([_without_omitted_defaults(p, dataclasses.asdict(p))
                       if dataclasses.is_dataclass(p) else p for p in parts],
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]



__all__ = ["ALGORITHMS", "Algorithm", "CHOICES", "DATASETS", "HASH_OMITS_DEFAULT",
           "LATENT_TARGET_RETURNS", "MEASURED_MEDIUM_RULE", "MODES",
           "ORIGINAL_MEDIUM_STEPS", "PRESETS", "ROLLOUT_ACTIONS", "SHARED_STAGES",
           "DatasetConfig", "EvalConfig", "MetaDTConfig", "RunConfig", "SACConfig",
           "SimulatorConfig", "SplitConfig", "WorldModelConfig", "algo_names", "check_algo",
           "env_presets", "make_env", "omitted_defaults", "resolve", "stage_hash", "validate"]
