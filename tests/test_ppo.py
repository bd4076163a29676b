"""Design-conditioned PPO: GAE against a hand-written reference, the closed-form Gaussian and the
numpy policy against torch, the flat-buffer optimiser against a plain one, and learning a task it
must solve."""

import copy

import numpy as np
import pytest
import torch
import torch.nn as nn
from torch.distributions import Normal

from coaegis.common.flat_adam import flatten_parameters
from coaegis.common.ppo import (
    ActorCritic,
    PPOConfig,
    PPOLearner,
    RolloutBatch,
    RunningMeanStd,
    compute_gae,
    gaussian_entropy,
    gaussian_log_prob,
    normalise_obs,
    policy_from_state,
)


def reference_gae(rewards, values, terms, truncs, boot, last, gamma, lam):
    """Per-slot, per-step GAE written the slow, obvious way."""
    T, n = rewards.shape
    adv = np.zeros((T, n))
    for j in range(n):
        for t in range(T):
            total, discount = 0.0, 1.0
            for u in range(t, T):
                if terms[u, j]:
                    nxt = 0.0
                elif truncs[u, j]:
                    nxt = boot[u, j]
                else:
                    nxt = values[u + 1, j] if u + 1 < T else last[j]
                delta = rewards[u, j] + gamma * nxt - values[u, j]
                total += discount * delta
                if terms[u, j] or truncs[u, j]:
                    break
                discount *= gamma * lam
            adv[t, j] = total
    return adv


def test_gae_matches_reference_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, n = 12, 3
    rewards, values = rng.normal(size=(T, n)), rng.normal(size=(T, n))
    terms, truncs = np.zeros((T, n), bool), np.zeros((T, n), bool)
    terms[3, 0], truncs[7, 0], truncs[11, 1], terms[5, 2], truncs[6, 2] = True, True, True, True, True
    boot, last = rng.normal(size=(T, n)) * truncs, rng.normal(size=n)
    adv, ret = compute_gae(rewards, values, terms, truncs, boot, last, 0.97, 0.9)
    np.testing.assert_allclose(adv, reference_gae(rewards, values, terms, truncs, boot, last, 0.97, 0.9), rtol=1e-12)
    np.testing.assert_allclose(ret, adv + values)


def test_truncation_bootstraps_but_termination_does_not():
    rewards, values = np.zeros((1, 2)), np.zeros((1, 2))
    terms, truncs = np.array([[True, False]]), np.array([[False, True]])
    boot = np.array([[5.0, 5.0]])
    adv, _ = compute_gae(rewards, values, terms, truncs, boot, np.array([9.0, 9.0]), 0.5, 1.0)
    assert adv[0, 0] == 0.0 and adv[0, 1] == 2.5


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(1)
    data = rng.normal(3.0, 2.0, size=(1000, 4))
    rms = RunningMeanStd((4,))
    for chunk in np.array_split(data, 7):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-6)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)


def test_closed_form_gaussian_equals_torch_normal_to_the_bit():
    torch.manual_seed(0)
    mean, action = torch.randn(512, 3), torch.randn(512, 3) * 2
    log_std_param = torch.tensor([[-1.3, 0.0, 0.7]])
    std = torch.exp(log_std_param.expand_as(mean))
    normal = Normal(mean, std)
    assert torch.equal(gaussian_log_prob(action, mean, std), normal.log_prob(action).sum(-1))
    assert torch.equal(gaussian_entropy(std), normal.entropy().sum(-1))
    # ... and so are their gradients (what the PPO update differentiates)
    mean.requires_grad_(True), log_std_param.requires_grad_(True)
    grads = []
    for closed_form in (True, False):
        std = torch.exp(log_std_param.expand_as(mean))
        if closed_form:
            log_prob, entropy = gaussian_log_prob(action, mean, std), gaussian_entropy(std)
        else:
            normal = Normal(mean, std)
            log_prob, entropy = normal.log_prob(action).sum(-1), normal.entropy().sum(-1)
        grads.append(torch.autograd.grad((log_prob * torch.linspace(-1, 1, 512)).mean() + entropy.mean(),
                                         (mean, log_std_param)))
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def test_numpy_policy_matches_the_torch_actor_critic():
    config = PPOConfig(init_log_std=-0.4)
    learner = PPOLearner(4, 2, 2, 16, config, total_updates=1, seed=7)
    learner.obs_rms.update(np.random.default_rng(0).normal(1.0, 3.0, size=(100, 4)))
    policy = policy_from_state(learner.policy_state(), 4, 2, 2, config)
    rng = np.random.default_rng(1)
    obs, designs = rng.normal(size=(16, 4)).astype(np.float32), rng.uniform(-1, 1, (16, 2)).astype(np.float32)
    noise = rng.standard_normal((16, 2))
    action, logprob, value = policy.act(obs, designs, noise)
    obs_norm = normalise_obs(obs, learner.obs_rms.mean, learner.obs_rms.var, config.clip_obs)
    x = torch.from_numpy(np.concatenate([obs_norm, designs], axis=-1))
    with torch.no_grad():
        mean = learner.model.actor_mean(x)
        expected_action = mean + torch.exp(learner.model.actor_logstd) * torch.from_numpy(noise.astype(np.float32))
        _, expected_logprob, _, expected_value = learner.model.get_action_and_value(x, torch.from_numpy(action))
    assert action.dtype == logprob.dtype == value.dtype == np.float32
    assert action.shape == (16, 2) and logprob.shape == value.shape == (16,)
    # float32 rounding apart (numpy's matrix products are not torch's), the same numbers
    np.testing.assert_allclose(action, expected_action.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logprob, expected_logprob.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(value, expected_value.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(policy.act(obs, designs, None)[0], mean.numpy(), rtol=1e-5, atol=1e-6)
    assert np.array_equal(policy.value(obs, designs), value)
    again = policy.act(obs, designs, noise)  # and deterministic, call after call
    assert all(np.array_equal(a, b) for a, b in zip(again, (action, logprob, value)))


@pytest.mark.integration
def test_flat_buffer_adam_and_clip_equal_per_tensor_ones_to_the_bit():
    torch.manual_seed(0)
    plain = ActorCritic(3, 1, 2)
    flat_model = copy.deepcopy(plain)
    flat, grad_views = flatten_parameters(flat_model)
    opt_plain = torch.optim.Adam(plain.parameters(), lr=1e-2, eps=1e-5)
    opt_flat = torch.optim.Adam([flat], lr=1e-2, eps=1e-5)
    x, actions, weights = torch.randn(64, 4), torch.randn(64, 2), torch.randn(64)
    for step in range(20):
        for opt in (opt_plain, opt_flat):
            opt.param_groups[0]["lr"] = 1e-2 * (1 - step / 20)
        for model in (plain, flat_model):
            _, log_prob, entropy, value = model.get_action_and_value(x, actions)
            loss = -(log_prob * weights).mean() - 0.01 * entropy.mean() + 50 * (value**2).mean()
            if model is plain:
                opt_plain.zero_grad()
                loss.backward()
                norm_plain = nn.utils.clip_grad_norm_(plain.parameters(), 0.5)
                opt_plain.step()
            else:
                flat.grad.zero_()
                loss.backward()
                norm_flat = nn.utils.get_total_norm(grad_views, foreach=True)
                nn.utils.clip_grads_with_norm_([flat], 0.5, norm_flat, foreach=True)
                opt_flat.step()
        assert norm_plain > 0.5 and torch.equal(norm_plain, norm_flat)  # the clip was active
    for (name, a), b in zip(plain.named_parameters(), flat_model.parameters()):
        assert torch.equal(a, b), name
        assert b.data_ptr() != a.data_ptr() and flat.data_ptr() <= b.data_ptr() < flat.data_ptr() + 4 * flat.numel()


class ReachTarget:
    """x' = x + 0.2 gain(d) a, reward -|x' - g|; the design d in [-1, 1] scales the actuator gain,
    so the policy must use the design input to act well for every design. As in co-design, a
    slot's design is fixed for a whole batch (the learner redraws them between batches)."""

    obs_dim, act_dim, episode_steps = 2, 1, 20

    def __init__(self, n, seed):
        self.n, self.rng = n, np.random.default_rng(seed)
        self.designs = self.rng.uniform(-1, 1, size=(n, 1))
        self.t = np.zeros(n, int)
        self.x, self.g = self.rng.uniform(-1, 1, n), self.rng.uniform(-1, 1, n)

    def obs(self):
        return np.stack([self.x, self.g], 1).astype(np.float32)

    def step(self, a):
        gain = 1.0 + 0.6 * self.designs[:, 0]
        self.x = np.clip(self.x + 0.2 * gain * np.clip(a[:, 0], -1, 1), -2, 2)
        reward = -np.abs(self.x - self.g)
        self.t += 1
        trunc = self.t >= self.episode_steps
        final = self.obs()
        idx = np.flatnonzero(trunc)
        self.x[idx], self.g[idx], self.t[idx] = self.rng.uniform(-1, 1, idx.size), self.rng.uniform(-1, 1, idx.size), 0
        return reward, np.zeros(self.n, bool), trunc, final


def evaluate(policy, env_seed, episodes=64):
    env = ReachTarget(episodes, env_seed)
    total = np.zeros(episodes)
    for _ in range(env.episode_steps):
        action, _, _ = policy.act(env.obs(), env.designs.astype(np.float32), None)
        reward, _, _, _ = env.step(action)
        total += reward
    return total.mean()


@pytest.mark.integration
def test_ppo_learns_design_conditioned_reaching():
    torch.set_num_threads(1)
    n, T, updates = 16, 60, 45
    config = PPOConfig(learning_rate=1e-3, num_minibatches=4, update_epochs=8, gamma=0.95)
    learner = PPOLearner(2, 1, 1, n, config, total_updates=updates, seed=0)
    noise_rng = np.random.default_rng(2)

    def current_policy():
        return policy_from_state(learner.policy_state(), 2, 1, 1, config)

    before = evaluate(current_policy(), env_seed=99)
    for update in range(updates):
        env = ReachTarget(n, 1000 + update)  # fresh designs and episodes every batch
        policy = current_policy()
        buf = {k: [] for k in ("obs", "designs", "actions", "logprobs", "rewards", "terms", "truncs", "values", "boot")}
        for _ in range(T):
            obs, designs = env.obs(), env.designs.astype(np.float32).copy()
            action, logprob, value = policy.act(obs, designs, noise_rng.standard_normal((n, 1)))
            reward, term, trunc, final = env.step(action)
            boot = np.where(trunc, policy.value(final, designs), 0.0)
            for k, v in zip(buf, (obs, designs, action, logprob, reward, term, trunc, value, boot)):
                buf[k].append(v)
        batch = RolloutBatch(
            obs=np.stack(buf["obs"]), designs=buf["designs"][0], actions=np.stack(buf["actions"]),
            logprobs=np.stack(buf["logprobs"]), rewards=np.stack(buf["rewards"]), terminations=np.stack(buf["terms"]),
            truncations=np.stack(buf["truncs"]), values=np.stack(buf["values"]),
            bootstrap_values=np.stack(buf["boot"]), last_values=policy.value(env.obs(), env.designs.astype(np.float32)))
        learner.update(batch)
    after = evaluate(current_policy(), env_seed=99)
    # A random policy scores about -12 here, the optimum about -2.5 (distance is closed within a few steps).
    assert before < -7.0
    assert after > -4.0, f"PPO did not learn to reach the target: {before:.2f} -> {after:.2f}"


def test_checkpoint_round_trip_gives_identical_updates():
    config = PPOConfig(num_minibatches=2, update_epochs=2)
    rng = np.random.default_rng(3)
    T, n = 8, 4
    batch = RolloutBatch(
        obs=rng.normal(size=(T, n, 2)).astype(np.float32), designs=rng.uniform(-1, 1, (n, 1)).astype(np.float32),
        actions=rng.normal(size=(T, n, 1)).astype(np.float32), logprobs=rng.normal(size=(T, n)).astype(np.float32),
        rewards=rng.normal(size=(T, n)), terminations=np.zeros((T, n), bool), truncations=np.zeros((T, n), bool),
        values=rng.normal(size=(T, n)).astype(np.float32), bootstrap_values=np.zeros((T, n), np.float32),
        last_values=rng.normal(size=n).astype(np.float32))
    a = PPOLearner(2, 1, 1, n, config, total_updates=10, seed=5)
    a.update(batch)
    b = PPOLearner(2, 1, 1, n, config, total_updates=10, seed=6)
    b.load_state_dict(a.state_dict())
    sa, sb = a.update(batch), b.update(batch)
    assert sa == sb
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(va, vb), ka


def test_invalid_hyperparameters_name_the_field():
    with pytest.raises(ValueError, match="ppo.clip_coef"):
        PPOConfig(clip_coef=0.0)


@pytest.mark.integration
def test_a_rollout_worker_imports_neither_torch_nor_scipy():
    """Workers act with the numpy policy: importing the worker service pulls in neither torch
    (~2 s and ~300 MB) nor scipy.stats (~1.4 s), so a worker starts in a fraction of a second."""
    import subprocess
    import sys

    code = ("import sys, coaegis.services.rollout_worker.service, coaegis.common.config, coaegis.common.cases; "
            "print(sorted(m for m in ('torch', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_policy_rejects_tensors_that_do_not_make_the_configured_network():
    config = PPOConfig(hidden_sizes=(8, 8))
    state = PPOLearner(3, 1, 2, 4, config, total_updates=1, seed=0).policy_state()
    policy_from_state(state, 3, 1, 2, config)  # the control: it fits
    with pytest.raises(ValueError, match="actor_mean.0: shapes"):
        policy_from_state(state, 4, 1, 2, config)
    with pytest.raises(KeyError, match="critic.4.weight"):
        policy_from_state({**state, "tensors": {k: v for k, v in state["tensors"].items() if k != "critic.4.weight"}},
                          3, 1, 2, config)
    with pytest.raises(KeyError, match="unexpected tensor extra"):
        policy_from_state({**state, "tensors": {**state["tensors"], "extra": np.zeros(1, np.float32)}}, 3, 1, 2, config)
    with pytest.raises(ValueError, match=r"must be \(1, 2\)"):
        policy_from_state({**state, "action_std": np.ones((1, 3), np.float32)}, 3, 1, 2, config)
