"""`coaegis loadgen`: synthetic rollout workers speaking the real protocol, for scale tests."""
