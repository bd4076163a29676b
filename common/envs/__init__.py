"""Gymnasium views of the cases' simulators; importing this module registers them, one per case of
the registry that declares one (coaegis.common.cases.register_case's `gym_env`)."""

from gymnasium.envs.registration import register, registry

from coaegis.common.cases import gym_envs

_IDS = {case: env_id for case, (env_id, _) in gym_envs().items()}
SMD_ENV_ID = _IDS["smd"]
PPF_ENV_ID = _IDS["ppf"]
GLIDER_ENV_ID = _IDS["glider"]

for _env_id, _entry_point in gym_envs().values():
    # Guard: re-importing (e.g. module reload in tests or notebooks) must not re-register. No
    # max_episode_steps: each env truncates itself at its case's episode limit, and a second
    # TimeLimit would only duplicate that.
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point)
