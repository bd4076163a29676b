"""PPO's hyperparameters: one documented dataclass (CleanRL's continuous-action defaults).

Its own module so that what only reads a run's configuration (the config loader, rollout
workers) does not import torch; common/ppo.py, the algorithm, re-exports it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class PPOConfig:
    """PPO hyperparameters (defaults follow CleanRL's continuous-action PPO)."""

    learning_rate: float = 3e-4
    """Adam step size for actor and critic."""
    anneal_lr: bool = True
    """Linearly anneal the learning rate to zero over the run's updates."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    num_minibatches: int = 8
    """Minibatches per epoch (4096 transitions -> 512 per minibatch)."""
    update_epochs: int = 10
    """Passes over each batch."""
    norm_adv: bool = True
    """Normalise advantages within each minibatch."""
    clip_coef: float = 0.2
    """Surrogate clipping epsilon."""
    clip_vloss: bool = True
    """Clip the value loss around the rollout's value estimates."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    target_kl: float | None = None
    """Stop the epoch loop early once the approximate KL exceeds this (None: never)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of both actor and critic (tanh)."""
    init_log_std: float = 0.0
    """Initial state-independent log standard deviation of the Gaussian policy."""
    normalize_obs: bool = True
    """Running mean/std observation normalisation (statistics travel with the weights)."""
    normalize_reward: bool = True
    """Scale rewards by the running std of the discounted return (learner-side only)."""
    clip_obs: float = 10.0
    """Clip normalised observations to +-clip_obs."""
    clip_reward: float = 10.0
    """Clip scaled rewards to +-clip_reward."""

    def __post_init__(self) -> None:
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        checks = {
            "learning_rate": self.learning_rate > 0,
            "gamma": 0 < self.gamma <= 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "num_minibatches": self.num_minibatches >= 1,
            "update_epochs": self.update_epochs >= 1,
            "clip_coef": self.clip_coef > 0,
            "max_grad_norm": self.max_grad_norm > 0,
            "hidden_sizes": len(self.hidden_sizes) >= 1 and min(self.hidden_sizes) >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"ppo.{name}: invalid value {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d
