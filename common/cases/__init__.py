"""Simulated case studies: physics as plain functions plus batched simulators."""
