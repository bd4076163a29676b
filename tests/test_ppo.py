"""Design-conditioned PPO: GAE against a hand-written reference, and learning a task it must solve."""

import numpy as np
import pytest
import torch

from common.ppo import PPOConfig, PPOLearner, RolloutBatch, RunningMeanStd, compute_gae, policy_from_state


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
