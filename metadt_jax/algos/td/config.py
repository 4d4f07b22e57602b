"""Typed, frozen configs of the TD-based baselines CORRO and CSRO, one per stage, their presets
and their validation.

A CORRO or CSRO run's RunConfig carries `td` (the z-conditioned offline actor-critic both share)
and the algorithm's own encoder stage (`corro` or `csro`) as its own stages; the Meta-DT
stages of the same RunConfig are resolved as usual but unused. Presets: "paper" takes the
original code's values (PKU-RL/CORRO offline_rl_config/args_point_robot_v1.py and
relabel_model_config; MoreanP/CSRO configs/point-robot.json and configs/default.py) where they
exist, "default" fits a 2-core CPU in minutes, "smoke" runs in seconds.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict

from metadt_jax.core.checks import (check, check_choice, check_eval_every, check_positive,
                                    check_positive_ints)


@dataclasses.dataclass(frozen=True)
class TDConfig:
    """TD3+BC (Fujimoto & Gu 2021) on [s, z], the offline actor-critic of both baselines (the
    originals use SAC / BRAC; TD3+BC is the simpler offline learner), and the aligned test-time
    protocol (Meta-DT paper Sec. 5.2)."""
    hidden: int = 256              # width of actor and critic hidden layers
    layers: int = 2                # hidden layers of the actor and of each critic
    actor_lr: float = 3e-4         # Adam learning rate of the actor
    critic_lr: float = 3e-4        # Adam learning rate of the critics
    batch_size: int = 256          # transitions per critic step: meta_batch tasks x the rest
    meta_batch: int = 16           # tasks per step, each with its own context (originals: 16)
    # Transitions of a training context: random transitions of the batch task's offline data,
    # their number drawn uniformly in [0, context_size] (0: z = 0, the empty context that the
    # aligned zero-shot setting starts every episode with).
    context_size: int = 20
    steps: int = 100000            # critic steps; the actor steps every policy_freq of them
    gamma: float = 0.99            # discount
    tau: float = 0.005             # Polyak rate of the target networks
    alpha: float = 2.5             # TD3+BC's lambda = alpha / mean|Q|
    policy_noise: float = 0.2      # target policy smoothing (actions in [-1, 1])
    noise_clip: float = 0.5        # clip of the target policy smoothing noise
    policy_freq: int = 2           # critic steps per actor step
    log_every: int = 1000          # steps per logged loss (and per resumable chunk)
    # Aligned zero-shot: z_t from the agent's own last h transitions of the current episode,
    # as Meta-DT's h-step context (paper h = 4); 0 = every earlier step of the episode.
    context_horizon: int = 4


@dataclasses.dataclass(frozen=True)
class CORROConfig:
    """CORRO (Yuan & Lu 2022): a transition encoder trained with InfoNCE against negatives that
    share the anchor's (s, a), then frozen while the actor-critic learns on [s, z]."""
    latent_dim: int = 5            # dim of z
    hidden: int = 64               # width of the encoder hidden layers
    layers: int = 2                # encoder hidden layers
    lr: float = 3e-4               # Adam learning rate of the encoder
    batch_size: int = 64           # anchors (each with one positive)
    negatives: int = 16            # negatives per anchor
    temperature: float = 0.1       # InfoNCE temperature
    # Where negatives' (r, s') come from: "noise" (reward / transition randomisation) or
    # "model" (a conditional VAE of (r, s') given (s, a) fitted on all training tasks).
    negative_source: str = "model"
    # Randomisation noise in units of the training-task standard deviation of the reward and
    # of each state dimension (the original adds N(0, 0.5^2) to raw Point-Robot rewards).
    reward_noise_std: float = 1.0
    state_noise_std: float = 0.0   # state randomisation noise (x each dimension's std)
    steps: int = 200000            # encoder training steps
    log_every: int = 1000          # steps per logged loss
    # The generative model (negative_source="model"; CORRO relabel_model_config).
    model_latent: int = 5
    model_hidden: int = 64         # hidden width of the negatives' CVAE
    model_layers: int = 1          # hidden layers of the CVAE
    model_beta: float = 0.2        # weight of the KL term
    model_lr: float = 3e-4         # Adam learning rate of the CVAE
    model_batch_size: int = 128    # transitions per CVAE step
    model_steps: int = 70000       # CVAE training steps
    # Few-shot episode 1 (its context for the next ones): CORRO collects it "with an arbitrary
    # policy"; "policy" = its own policy with in-episode context, "uniform" = random actions.
    exploration: str = "policy"


@dataclasses.dataclass(frozen=True)
class CSROConfig:
    """CSRO (Gao et al. 2023): a context encoder trained with FOCAL's distance-metric loss and a
    CLUB upper bound of I(z; (s, a)) against a variational q(z | s, a), jointly with (but not
    through) the actor-critic."""
    latent_dim: int = 20           # dim of z
    hidden: int = 200              # width of the encoder hidden layers
    layers: int = 3                # encoder hidden layers
    lr: float = 3e-4               # Adam learning rate of the encoder
    club_hidden: int = 200         # width of the variational q(z | s, a)
    club_layers: int = 3           # hidden layers of q(z | s, a)
    club_lr: float = 3e-4          # Adam learning rate of q(z | s, a)
    dml_weight: float = 10.0       # CSRO z_loss_weight
    # Weight of our CLUB estimate (Gaussian log-likelihoods summed over z's dimensions). The
    # original's club_loss_weight 25 multiplies the mean over z's dimensions of the quadratic
    # terms without the 1/2, i.e. 25 * 2 / latent_dim of this estimate: 2.5 at latent_dim 20.
    club_weight: float = 2.5
    # Few-shot episode 1: CSRO's non-prior context collection, actions uniform at random.
    exploration: str = "uniform"


CHOICES = {"negative_source": ("noise", "model"), "exploration": ("policy", "uniform")}

# Point-Robot's training-task rewards have standard deviation ~0.26 (Medium data), so the
# original's N(0, 0.5^2) reward randomisation is ~2 standard deviations.
_POINT_ROBOT = {
    "paper": {
        # Originals: meta-batch 16 x 256 transitions; CORRO 1000 iterations x 200 updates of the
        # encoder and of the policy (discount 0.99), its CVAE 100 epochs (~70k steps of 128);
        # CSRO 65 x 1000 steps, discount 0.9 (point-robot.json).
        "td": dict(batch_size=4096, meta_batch=16, context_size=20),
        "td@corro": dict(steps=200000, gamma=0.99),
        "td@csro": dict(steps=65000, gamma=0.9),
        "corro": dict(steps=200000, model_steps=70000, reward_noise_std=2.0),
        "csro": dict(),
    },
    "default": {
        # A 2-core CPU, 5 seeds in about 6 (CORRO) and 10 (CSRO) minutes: 16 x 16 transitions
        # per step, 128-wide networks, 20k critic steps, 50k encoder steps.
        "td": dict(hidden=128, batch_size=256, meta_batch=16, context_size=20, steps=20000,
                   gamma=0.9),
        "corro": dict(steps=50000, model_steps=70000, reward_noise_std=2.0),
        "csro": dict(hidden=128, club_hidden=128),
    },
    "smoke": {
        "td": dict(hidden=32, batch_size=32, meta_batch=4, context_size=8, steps=40,
                   log_every=20),
        "corro": dict(hidden=16, batch_size=16, negatives=4, steps=40, log_every=20,
                      model_hidden=16, model_batch_size=32, model_steps=40),
        "csro": dict(latent_dim=8, hidden=32, layers=2, club_hidden=32, club_layers=2),
    },
}
# Other envs (MuJoCo, Meta-World): the original defaults at paper size, CPU sizes otherwise.
_GENERIC = {
    "paper": {"td": dict(batch_size=4096, meta_batch=16, context_size=200, steps=200000),
              "corro": dict(), "csro": dict()},
    "default": {"td": dict(hidden=128, batch_size=256, context_size=50, steps=5000),
                "corro": dict(steps=5000, model_steps=2000),
                "csro": dict(hidden=128, club_hidden=128)},
    "smoke": _POINT_ROBOT["smoke"],
}
TD_PRESETS: Dict[str, Dict[str, Dict[str, Dict[str, Any]]]] = {"point_robot": _POINT_ROBOT}


def td_presets(env: str) -> Dict[str, Dict[str, Dict[str, Any]]]:
    """preset name -> stage -> fields of the TD baselines' stages on `env`."""
    return TD_PRESETS.get(env, _GENERIC)


def validate_td(cfg) -> None:
    """Value ranges of the shared `td` stage of a TD algorithm's RunConfig, and what bounds
    eval.eval_every there (its critic steps)."""
    t = cfg.td
    check_positive_ints(("td.hidden", t.hidden), ("td.layers", t.layers),
                        ("td.batch_size", t.batch_size), ("td.meta_batch", t.meta_batch),
                        ("td.context_size", t.context_size), ("td.steps", t.steps),
                        ("td.policy_freq", t.policy_freq), ("td.log_every", t.log_every))
    check(t.batch_size % t.meta_batch == 0, "td.batch_size", "a multiple of td.meta_batch",
          t.batch_size)
    check(t.log_every % t.policy_freq == 0, "td.log_every", "a multiple of td.policy_freq",
          t.log_every)
    check(t.steps % t.log_every == 0, "td.steps", "a multiple of td.log_every", t.steps)
    check(isinstance(t.context_horizon, int) and t.context_horizon >= 0, "td.context_horizon",
          "an integer >= 0 (0 = the whole episode so far)", t.context_horizon)
    check_positive(("td.actor_lr", t.actor_lr), ("td.critic_lr", t.critic_lr),
                   ("td.alpha", t.alpha))
    check(0 <= t.gamma < 1, "td.gamma", "in [0, 1)", t.gamma)
    check(0 < t.tau <= 1, "td.tau", "in (0, 1]", t.tau)
    check(t.policy_noise >= 0 and t.noise_clip >= 0, "td.policy_noise/noise_clip", ">= 0",
          (t.policy_noise, t.noise_clip))
    check_eval_every(cfg.eval.eval_every, "td", t.log_every, t.steps)


def validate_corro(cfg) -> None:
    c = cfg.corro
    check_positive_ints(("corro.latent_dim", c.latent_dim), ("corro.hidden", c.hidden),
                        ("corro.layers", c.layers), ("corro.batch_size", c.batch_size),
                        ("corro.negatives", c.negatives), ("corro.steps", c.steps),
                        ("corro.log_every", c.log_every),
                        ("corro.model_latent", c.model_latent),
                        ("corro.model_hidden", c.model_hidden),
                        ("corro.model_layers", c.model_layers),
                        ("corro.model_batch_size", c.model_batch_size),
                        ("corro.model_steps", c.model_steps))
    check_positive(("corro.lr", c.lr), ("corro.model_lr", c.model_lr),
                   ("corro.temperature", c.temperature))
    check(c.reward_noise_std >= 0 and c.state_noise_std >= 0,
          "corro.reward_noise_std/state_noise_std", ">= 0",
          (c.reward_noise_std, c.state_noise_std))
    check(c.negative_source != "noise" or c.reward_noise_std + c.state_noise_std > 0,
          "corro.reward_noise_std + state_noise_std", "> 0 with negative_source=noise",
          (c.reward_noise_std, c.state_noise_std))
    check(c.model_beta >= 0, "corro.model_beta", ">= 0", c.model_beta)
    check_choice("corro.negative_source", c.negative_source, CHOICES["negative_source"])
    check_choice("corro.exploration", c.exploration, CHOICES["exploration"])


def validate_csro(cfg) -> None:
    c = cfg.csro
    check_positive_ints(("csro.latent_dim", c.latent_dim), ("csro.hidden", c.hidden),
                        ("csro.layers", c.layers), ("csro.club_hidden", c.club_hidden),
                        ("csro.club_layers", c.club_layers))
    check_positive(("csro.lr", c.lr), ("csro.club_lr", c.club_lr))
    check(c.dml_weight >= 0 and c.club_weight >= 0, "csro.dml_weight/club_weight", ">= 0",
          (c.dml_weight, c.club_weight))
    check_choice("csro.exploration", c.exploration, CHOICES["exploration"])
