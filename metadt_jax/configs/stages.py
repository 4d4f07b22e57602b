"""The stages' typed, frozen configs (one dataclass per stage that every run carries), the
names a run chooses among, and the arithmetic of SAC's checkpoint layout."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Tuple

# A field with this metadata key set is left out of `stage_hash` while it holds its default, so
# that adding it (its default reproducing what the code did before) keeps the hashes, and so the
# saved outputs, of every existing config.
HASH_OMITS_DEFAULT = "hash_omits_default"


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Per-task SAC (paper Table 4)."""
    total_steps: int = 2000        # env steps per task (all its envs together)
    warmup_steps: int = 100        # uniform-random actions before the first update
    save_every: int = 40           # checkpoint frequency (env steps per task)
    # Envs per task stepped in lock step, and gradient updates after each step of them
    # (paper: 1 and 1). total_steps counts env steps per task over all its envs.
    envs_per_task: int = 1
    updates_per_iteration: int = 1  # gradient updates after each lock-step env step
    hidden: int = 128              # width of the actor and critic hidden layers
    batch_size: int = 256          # transitions per gradient update
    lr: float = 3e-4               # Adam learning rate of actor and critics
    tau: float = 0.005             # Polyak rate of the target critics
    gamma: float = 0.99            # discount
    alpha: float = 0.2             # fixed entropy coefficient
    score_episodes: int = 10       # episodes scoring each checkpoint
    # Score every n-th checkpoint and the last (`scored_checkpoints`); the Medium rule picks
    # among the scored ones (fixed Medium steps need no score). Each score costs
    # score_episodes whole episodes per task: on Meta-World, through its CPU simulators.
    score_every: int = dataclasses.field(default=1, metadata={HASH_OMITS_DEFAULT: True})
    random_episodes: int = 100     # episodes scoring the uniform-random policy (R_random)
    # Gradient updates per iteration of the compiled loop over one env step's updates
    # (`lax.scan`'s unroll): the same updates in the same order, in fewer loop iterations.
    update_unroll: int = dataclasses.field(default=1, metadata={HASH_OMITS_DEFAULT: True})


ROLLOUT_ACTIONS = ("stochastic", "deterministic")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    episodes_per_task: int = 100   # episodes of each dataset type per task
    # The Medium rule. With `medium_checkpoint_steps` empty: per task, the checkpoint whose
    # normalised return (R - R_random) / (R_expert - R_random) is nearest the middle of
    # [medium_low, medium_high], in range first (the paper's "one-third to one-half score of an
    # expert policy", App. B; low = high asks for that one normalised score). Otherwise the
    # checkpoint at these env steps: one step for every task, or one per task (task ids
    # 0..n-1), as the original's get_datasets.py fixes them per env (the paper presets).
    medium_low: float = 1 / 3
    medium_high: float = 1 / 2     # upper end of the Medium rule's normalised range
    # Fixed Medium checkpoints (env steps): see medium_low; [] = the normalised rule.
    medium_checkpoint_steps: Tuple[int, ...] = dataclasses.field(
        default=(), metadata={HASH_OMITS_DEFAULT: True})
    # Share of Expert episodes in the Mixed data (the rest are Medium).
    mixed_expert_fraction: float = 0.3
    # How the dataset rollouts and the checkpoint scores act: "stochastic" samples the SAC
    # policy (the original's released code, every env), "deterministic" takes its mode
    # tanh(mean) (its first commit's MuJoCo and Meta-World data, and their presets here; with
    # the fixed entropy ratio 0.2 of Table 4, sampling costs Cheetah-Vel experts ~30 return).
    rollout_actions: str = "stochastic"
    seed: int = 0                  # seed of SAC and of the rollouts


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Context-aware world model (paper Sec. 4.1, App. D)."""
    context_horizon: int = 4       # h
    input_embed_dim: int = 16      # Linear -> 16 per input of the context encoder
    gru_hidden: int = 128          # hidden size of the context encoder GRU
    latent_dim: int = 16           # dim of z
    decoder_hidden: int = 128      # width of the reward / transition decoders
    decoder_layers: int = 2        # hidden layers of each decoder
    decoders: str = "both"         # paper: both; original: one per env ("reward"|"transition")
    reward_uses_next_state: bool = True   # App. D and original: R(s, a, s', z)
    # Standardise states and rewards inside the model with training-task statistics (the
    # paper does not say; the original feeds raw values: False).
    normalize: bool = True
    lr: float = 1e-3               # Adam learning rate
    batch_size: int = 128          # context windows per step
    steps: int = 20000             # training steps (Alg. 1)
    grad_clip: float = 1.0         # global gradient-norm clip
    valid_every: int = 1000        # model selection on held-out episodes of TRAINING tasks
    valid_fraction: float = 0.1    # share of training-task episodes held out for validation
@dataclasses.dataclass(frozen=True)
class MetaDTConfig:
    """Causal transformer and its training (paper Sec. 4.3, App. D, Table 6)."""
    seq_len: int = 8               # K
    prompt_len: int = 3            # k
    n_layers: int = 3              # transformer blocks
    n_heads: int = 1               # attention heads per block
    d_model: int = 128             # token embedding width
    mlp_dim: int = 512             # hidden width of each block MLP
    dropout: float = 0.1           # dropout rate (embeddings, attention, MLP)
    lr: float = 1e-4               # AdamW peak learning rate
    weight_decay: float = 1e-4     # AdamW weight decay
    warmup_steps: int = 10000      # linear learning-rate warm-up steps
    grad_clip: float = 0.25        # global gradient-norm clip
    batch_size: int = 128          # training windows per step
    steps: int = 100000            # training steps (Alg. 2)
    use_context: bool = True       # z tokens from the frozen context encoder
    use_prompt: bool = True        # 3-token-per-step prompt prefix
    z_layout: str = "token"        # paper: own z token (3k + 4K tokens); original: "fused"
    prompt_selection: str = "argmax"   # paper: argmax; original: "proportional"; "random" = w/o_com
    # Earliest step a prompt window may start, in training and at test time alike. 0: any
    # window (Eq. 4). The original's windows start at the context horizon h (its
    # meta_dt/dataset.py:148 and train_meta_dt.py:418, `np.arange(context_horizon, ...)`):
    # before step h, z_t comes from a zero-padded context, and the world model's error there
    # measures the missing history, which every task's start-up shares.
    prompt_min_start: int = dataclasses.field(default=0, metadata={HASH_OMITS_DEFAULT: True})
    demo_trajectories: int = 5     # top-return trajectories per training task form D_demo
    # Where test-time prompts come from: the agent's own episodes (Meta-DT, Alg. 4) or the
    # test task's expert demonstrations (Prompt-DT's protocol; few-shot only).
    prompt_source: str = "own_rollouts"
    # The return slot of each step: return-to-go (DT) or Generalized DT's normalised histogram
    # of future rewards over `histogram_bins` bins of the training-task reward range.
    return_token: str = "rtg"
    histogram_bins: int = 30       # bins of Generalized DT's future-reward histogram
    prompt_dropout: float = 0.2    # fraction of training samples without prompt (for zero-shot)
    no_prompt_steps: int = 0       # original: the first 20k steps train without a prompt
    # Which transformer a zero-shot run evaluates: "prompted", the few-shot model with its
    # prompt off (prompt_dropout trains it for that), or "prompt_free", one trained with no
    # prompt at all, as the original's zero-shot model (train_meta_dt.py `--zero_shot`:
    # prompt None at every step, :283); the paper's zero-shot Meta-DT figures equal its
    # w/o_prompt ablation's (Table 3 against Table 5: 542.4 / 542.44 Cheetah-Dir, 368.9 / 368.94
    # Ant-Dir). Only prompts from the agent's own episodes are affected (not Prompt-DT's).
    zero_shot_model: str = dataclasses.field(default="prompted",
                                             metadata={HASH_OMITS_DEFAULT: True})
    compute_dtype: str = "float32"  # "bfloat16": mixed-precision blocks (float32 params)
    log_every: int = 1000          # steps per logged loss (and per resumable chunk)
@dataclasses.dataclass(frozen=True)
class EvalConfig:
    zero_shot_episodes: int = 5    # independent episodes per test task
    few_shot_episodes: int = 5     # sequential episodes per test task (first one has no prompt)
    # Few-shot D_demo (Alg. 4): each step's prompt trajectory is drawn from the agent's
    # `prompt_top_episodes` highest-return finished episodes in the task, as training draws
    # it from the data's top few (Alg. 2 line 2) and the original's evaluation from its top 3
    # (train_meta_dt.py:411); 0 = every finished episode (the paper's pseudo-code).
    prompt_top_episodes: int = 1
    # When a few-shot prompt is drawn: anew at every step (Alg. 4 line 7), or once per episode,
    # at its first step, and held to its end ("per_episode": the original, which draws one
    # window before each test episode, train_meta_dt.py:411-423).
    prompt_draw: str = "per_step"
    # What scores a few-shot prompt window of the agent's episode: its k steps' world-model
    # error ("window", Eq. 4, as in training) or the error from its start to the episode's end
    # ("to_episode_end": the original's evaluation, train_meta_dt.py:418-419).
    prompt_error_span: str = "window"
    # G*, from training tasks only: the mean (or max) over them of each one's best offline
    # return, or, per step, the best return of the training task whose mean z is nearest the
    # mean of the agent's own z so far ("nearest_train_task_best"; needs the world model), or
    # the larger of that and the mean ("max_mean_nearest_train_task_best": never a target
    # below what the inferred task's data already reach, which the return token would read
    # as another task, yet above the data where they are poor).
    target_return: str = "train_task_best_mean"
    train_tasks_evaluated: int = 5  # training tasks also evaluated (train_return_mean)
    eval_every: int = 0            # test return (both modes) every N training steps; 0 = end only


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """Which of the benchmark's training tasks the models learn from (the paper's study of
    15 / 30 / 45 training tasks); test tasks are always the held-out ones."""
    train_tasks: int = 0           # the first N training tasks; 0 = all


@dataclasses.dataclass(frozen=True)
class SimulatorConfig:
    """How an env with a simulator (the MJX ones, `Env.simulator_choices`) simulates: its
    constructor's settings, `envs.make(env, physics=..., matmul_precision=...)`. The data
    stage hashes the env's settings with its configs (`cache.data_stage_hash`), so data
    simulated one way are never served to a run of the other; every preset keeps the
    defaults."""
    # "fast": at most 4 solver and 8 line-search iterations, and Euler where the gym file asks
    # for RK4 (brax's MJX models); "exact": the gym files' settings (README: deviations).
    physics: str = dataclasses.field(default="fast", metadata={HASH_OMITS_DEFAULT: True})
    # The physics' matrix products: "highest" keeps them float32; "default" is JAX's choice,
    # TF32 on Ampere and later GPUs, under which Walker-Param diverged to NaN on an H200.
    matmul_precision: str = dataclasses.field(default="highest",
                                              metadata={HASH_OMITS_DEFAULT: True})


MODES = ("zero_shot", "few_shot")
# eval.target_return rules that read the training tasks' mean z at every step.
LATENT_TARGET_RETURNS = ("nearest_train_task_best", "max_mean_nearest_train_task_best")
DATASETS = ("medium", "expert", "mixed")
CHOICES = {
    "decoders": ("both", "reward", "transition"),
    "z_layout": ("token", "fused"),
    "prompt_selection": ("argmax", "proportional", "random"),
    "prompt_source": ("own_rollouts", "expert_demos"),
    "return_token": ("rtg", "histogram"),
    "compute_dtype": ("float32", "bfloat16"),
    "target_return": ("train_task_best_mean", "train_task_best_max", "nearest_train_task_best",
                      "max_mean_nearest_train_task_best"),
    "zero_shot_model": ("prompted", "prompt_free"),
    "prompt_draw": ("per_step", "per_episode"),
    "prompt_error_span": ("window", "to_episode_end"),
}


class CheckpointLayout(NamedTuple):
    """Where actor checkpoints fall relative to the lock-step episode rounds (one round =
    envs_per_task episodes = envs_per_task x horizon env steps of a task): either every
    `rounds_per_checkpoint` whole rounds, or `per_round` times inside each round (when
    save_every is shorter than a round, e.g. 2,000 steps with 50 envs of 200 steps)."""
    rounds_per_checkpoint: int   # 0 when checkpoints fall inside rounds
    per_round: int               # checkpoints per round (1 when rounds_per_checkpoint > 0)


def scored_checkpoints(n_ckpt: int, score_every: int) -> Tuple[int, ...]:
    """Indices of the checkpoints the data stage scores of a SAC run's n_ckpt (checkpoint i
    holds the actor after (i + 1) x save_every env steps): every score_every-th and the last."""
    return tuple(i for i in range(n_ckpt) if (i + 1) % score_every == 0 or i == n_ckpt - 1)


def checkpoint_layout(cfg: SACConfig, horizon: int) -> CheckpointLayout:
    """Raises ValueError unless save_every is a multiple of envs_per_task whose iterations
    (save_every / envs_per_task) divide, or are a multiple of, the horizon."""
    iterations, rest = divmod(cfg.save_every, cfg.envs_per_task)
    if rest == 0 and iterations % horizon == 0:
        return CheckpointLayout(iterations // horizon, 1)
    if rest == 0 and horizon % iterations == 0:
        return CheckpointLayout(0, horizon // iterations)
    raise ValueError(f"sac.save_every must be sac.envs_per_task ({cfg.envs_per_task}) x a "
                     f"divisor or multiple of the episode length ({horizon}); got "
                     f"{cfg.save_every}")
