"""Rollout worker service: steps design-conditioned env slots with the current policy."""
