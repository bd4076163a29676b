"""The policy a rollout worker acts with: ppo.ActorCritic's forward pass in numpy, no torch.

A worker rebuilds it from each weights message (`policy_from_state`) and calls it once per
environment step. numpy's per-operation overhead is a few times smaller than torch's at the
batch sizes a worker sees (docs/studies/performance.md, "Where the time goes"), and a worker that never
imports torch starts faster and holds less memory.

Same float32 formulas as ActorCritic; the outputs agree with it to float32 rounding (numpy's
matrix products are not torch's) and are deterministic for a given batch shape. The action
std and its log come from the learner (computed there with torch), since numpy's float32
exp and log round differently from torch's in the last bit.
"""

from __future__ import annotations

import math

import numpy as np

from coaegis.common.ppo_config import PPOConfig

LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def normalise_obs(obs: np.ndarray, mean: np.ndarray, var: np.ndarray, clip: float) -> np.ndarray:
    """(obs - mean) / std, clipped; float32 for the network."""
    return np.clip((obs - mean) / np.sqrt(var + 1e-8), -clip, clip).astype(np.float32)


def numpy_mlp(layers: list[tuple[np.ndarray, np.ndarray]], x: np.ndarray) -> np.ndarray:
    """ppo.mlp's forward pass: tanh after every layer but the last; layers are (W^T, b)."""
    for w, b in layers[:-1]:
        x = np.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


class Policy:
    """Inference-side design-conditioned Gaussian policy.

    Action noise is supplied by the caller (one generator per env slot), so a slot's actions
    depend only on its own stream, not on which worker steps it.
    """

    def __init__(self, actor_layers, critic_layers, std: np.ndarray, log_std: np.ndarray, obs_mean: np.ndarray,
                 obs_var: np.ndarray, clip_obs: float, normalize: bool):
        self.actor_layers, self.critic_layers = actor_layers, critic_layers
        self.std, self.log_std = std, log_std  # (1, act_dim) float32
        self.obs_mean, self.obs_var = obs_mean, obs_var
        self.clip_obs, self.normalize = clip_obs, normalize

    def _inputs(self, obs: np.ndarray, designs_norm: np.ndarray) -> np.ndarray:
        o = normalise_obs(obs, self.obs_mean, self.obs_var, self.clip_obs) if self.normalize else obs.astype(np.float32)
        return np.concatenate([o, designs_norm.astype(np.float32)], axis=-1)

    def act(self, obs: np.ndarray, designs_norm: np.ndarray, noise: np.ndarray | None):
        """Returns (unclipped action, log-prob, value); `noise=None` gives the deterministic mean."""
        x = self._inputs(obs, designs_norm)
        mean = numpy_mlp(self.actor_layers, x)
        action = mean if noise is None else mean + self.std * noise.astype(np.float32)
        # ppo.gaussian_log_prob, written for numpy arrays
        logprob = (-((action - mean) ** 2) / (2 * self.std**2) - self.log_std - LOG_SQRT_2PI).sum(-1)
        return action, logprob, numpy_mlp(self.critic_layers, x)[:, 0]

    def value(self, obs: np.ndarray, designs_norm: np.ndarray) -> np.ndarray:
        return numpy_mlp(self.critic_layers, self._inputs(obs, designs_norm))[:, 0]


def _layers(tensors: dict, prefix: str, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W^T, b) of the Linear layers `prefix`.0, .2, ... (ppo.mlp puts a Tanh between them),
    checked against the widths `sizes` (input first)."""
    layers = []
    for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        name = f"{prefix}.{2 * k}"
        try:
            weight, bias = np.asarray(tensors[f"{name}.weight"]), np.asarray(tensors[f"{name}.bias"])
        except KeyError as exc:
            raise KeyError(f"missing tensor {exc.args[0]}") from None
        if weight.shape != (fan_out, fan_in) or bias.shape != (fan_out,):
            raise ValueError(f"{name}: shapes {weight.shape}, {bias.shape}, expected ({fan_out}, {fan_in}), "
                             f"({fan_out},)")
        layers.append((weight.astype(np.float32).T.copy(), bias.astype(np.float32).copy()))
    return layers


def policy_from_state(state: dict, obs_dim: int, design_dim: int, act_dim: int, config: PPOConfig) -> Policy:
    """Rebuild a `Policy` from `PPOLearner.policy_state()` (e.g. a decoded weights message).
    Raises KeyError or ValueError when the tensors do not make the network config describes."""
    tensors = state["tensors"]
    hidden = list(config.hidden_sizes)
    actor = _layers(tensors, "actor_mean", [obs_dim + design_dim, *hidden, act_dim])
    critic = _layers(tensors, "critic", [obs_dim + design_dim, *hidden, 1])
    expected = {f"{p}.{2 * k}.{w}" for p in ("actor_mean", "critic") for k in range(len(hidden) + 1)
                for w in ("weight", "bias")} | {"actor_logstd"}
    unknown = sorted(set(tensors) - expected)
    if unknown:
        raise KeyError(f"unexpected tensor {unknown[0]}")
    std = np.asarray(state["action_std"], np.float32)
    log_std = np.asarray(state["action_log_std"], np.float32)
    if std.shape != (1, act_dim) or log_std.shape != (1, act_dim) or np.shape(tensors["actor_logstd"]) != (1, act_dim):
        raise ValueError(f"actor_logstd, action_std and action_log_std must be (1, {act_dim})")
    return Policy(actor, critic, std.copy(), log_std.copy(), np.asarray(state["obs_mean"]),
                  np.asarray(state["obs_var"]), config.clip_obs, config.normalize_obs)
