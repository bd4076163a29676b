"""coaegis shared library: design spaces, mixtures, PPO, cases, messages and config.

Nothing in here opens a network session or spawns a process."""
