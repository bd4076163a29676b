
import pytest


from runs import run_short  # noqa: E402


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """The shortened reference study (2 workers, seed 0), run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "short"
    return run_dir, run_short(run_dir)


@pytest.fixture(scope="session")
def final_choice_run(tmp_path_factory):
    """The reference study with final_candidates=6, final_pruned=true and final_episodes=6,
    which act only on the final evaluation, run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "candidates"
    return run_dir, run_short(run_dir, extra=("--set", "evaluation.final_candidates=6", "--set", "evaluation.final_pruned=true",
                                              "--set", "evaluation.final_episodes=6"))
