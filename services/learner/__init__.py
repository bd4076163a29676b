"""Learner service: PPO on batches gathered from rollout workers."""
