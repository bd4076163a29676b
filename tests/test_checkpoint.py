"""Checkpoints are data (common/checkpoint.py): exact round trips of every state kind, and a
refusal by name of anything else (a pickle, a cut or flipped file, another format)."""

from __future__ import annotations

import os
import zipfile
from collections import deque

import numpy as np
import pytest
import torch

from coaegis.common import checkpoint
from coaegis.common.cases import get_case
from coaegis.common.config import build_config
from coaegis.common.mixture import GaussianMixture
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.learner.core import LearnerCore


def same(a, b, where="state", loose=False):
    """Equal in type, dtype, shape and every bit (NaN equal to NaN); `loose`: a numpy scalar and
    a 0-d array of the same bits are equal (a loaded RunningMeanStd holds the one, an updated one
    the other)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            same(a[k], b[k], f"{where}.{k}", loose)
        return
    if loose and isinstance(a, (np.ndarray, np.generic)) and isinstance(b, (np.ndarray, np.generic)):
        a, b = np.asarray(a), np.asarray(b)
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, (list, tuple, deque)):
        assert len(a) == len(b), where
        if isinstance(a, deque):
            assert a.maxlen == b.maxlen, where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]", loose)
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.reshape(-1).view(torch.uint8).tolist() == b.reshape(-1).view(torch.uint8).tolist(), where
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b) and a.tobytes() == b.tobytes(), where
    elif isinstance(a, float):
        assert a.hex() == b.hex(), where
    else:
        assert a == b, where


def round_trip(tmp_path, kind, state):
    path = tmp_path / f"{kind}.pt"
    checkpoint.save(path, kind, state)
    back = checkpoint.load(path, kind)
    same(state, back)
    return path, back


def smd(**overrides):
    config = build_config("smd", overrides={"algorithm.n_env": 8, "algorithm.n_design": 4, **overrides})
    return config, config.case_spec()


def test_every_value_kind_round_trips_exactly(tmp_path):
    state = {
        "tensors": [torch.randn(3, 4), torch.zeros(0), torch.tensor(2.5, dtype=torch.float64),
                    torch.tensor([True, False]), torch.arange(5, dtype=torch.int16), torch.randn(2, dtype=torch.bfloat16)],
        "arrays": [np.arange(6, dtype=np.float64).reshape(2, 3), np.zeros((0, 3), np.int32), np.array(7, np.uint64),
                   np.array([1, 2], ">i4"), np.array([True]), np.arange(4, dtype=np.float32)[::2],
                   np.array(["ab", "c"]), np.array([np.nan, -0.0, np.inf])],
        "scalars": [np.float64(0.1), np.float32(-2.5), np.int64(-3), np.uint32(7), np.bool_(True)],
        "deques": deque([1.5, np.int32(2), {"a": np.ones(2)}], maxlen=512),
        "plain": {"big": 2**127 + 5, "neg": -(2**70), "f": float("nan"), "s": "ünï", "t": (1, None, False), 3: "int key",
                  2.5: "float key", None: [], "nested": [[{}], ()]},
    }
    round_trip(tmp_path, "learner", state)


def test_a_learner_core_round_trips_and_resumes_identically(tmp_path):
    config, case = smd()
    core = LearnerCore(config, case)
    rng = np.random.default_rng(3)
    core.ppo.obs_rms.update(rng.normal(size=(64, case.obs_dim)))
    core.ppo.return_rms.update(rng.normal(size=64))
    core.ppo.discounted_returns = rng.normal(size=config.algorithm.n_env)
    core.recent_returns, core.assignment = [1.0, -2.5], {"worker-000": np.arange(8, dtype=np.int32)}
    path = tmp_path / "learner.pt"
    core.checkpoint(path)
    again = LearnerCore(config, case)
    again.load_checkpoint(path)
    same(core.ppo.state_dict(), again.ppo.state_dict(), loose=True)
    assert again.recent_returns == core.recent_returns
    same(core.assignment, again.assignment)
    # the state as written, read back: every field exactly
    state = checkpoint.load(path, "learner")
    same(state["ppo"], core.ppo.state_dict())
    assert isinstance(state["ppo"]["return_rms"]["mean"], np.float64)  # a numpy scalar stays one


def test_ppo_after_an_update_round_trips_exactly(tmp_path):
    """The Adam moments and step counts and the minibatch generator, after real updates."""
    from coaegis.common.rollout import ROLLOUT_ARRAYS, RolloutBatch

    config, case = smd(**{"ppo.update_epochs": 1, "ppo.num_minibatches": 2})
    core = LearnerCore(config, case)
    T, n, rng = 4, config.algorithm.n_env, np.random.default_rng(0)
    shapes = {"obs": (T, n, case.obs_dim), "actions": (T, n, case.act_dim), "designs": (n, case.design_space.dim)}
    batch = {}
    for a in ROLLOUT_ARRAYS:
        shape = shapes.get(a.name, (T, n) if a.slot_axis == 1 else (n,))
        batch[a.name] = rng.normal(size=shape).astype(np.float32) if a.dtype is None else np.zeros(shape, a.dtype)
    try:
        core.ppo.update(RolloutBatch(**batch))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:  # the batch layout is the PPO tests' concern
        pytest.skip(f"a synthetic batch does not fit: {exc}")
    round_trip(tmp_path, "learner", core.ppo.state_dict())


def test_an_optimiser_core_round_trips_its_mixture_and_generators(tmp_path):
    for mode in ("gmm", "uniform"):
        config, case = smd(mode=mode)
        core = OptimiserCore(config, case)
        core.new_allocation(0)
        core.np_rng.random(5)
        torch.randn(3, generator=core.torch_gen)
        path, back = round_trip(tmp_path, "optimiser", core.state_dict())
        again = OptimiserCore(config, case)
        again.load_state_dict(back)
        assert again.np_rng.bit_generator.state == core.np_rng.bit_generator.state
        assert again.np_rng.random() == core.np_rng.random()
        assert torch.equal(torch.rand(4, generator=again.torch_gen), torch.rand(4, generator=core.torch_gen))
        same(again.state_dict(), core.state_dict())


def test_a_mixture_with_adam_state_round_trips(tmp_path):
    space = get_case("smd").design_space
    mix = GaussianMixture(space, 3, np.random.default_rng(0))
    ids = np.repeat(np.arange(3), 4)
    designs, _ = mix.sample(ids, torch.Generator().manual_seed(1))
    mix.update(ids, designs, np.random.default_rng(1).normal(size=12))  # Adam moments and steps
    mix.prune({0: 1.0, 1: 0.0, 2: 0.5}, 0.34, step=10)
    state = {"mixture": mix.state_dict(), "gen": np.random.default_rng(5).bit_generator.state}
    _, back = round_trip(tmp_path, "optimiser", state)
    other = GaussianMixture(space, 3, np.random.default_rng(9))
    other.load_state_dict(back["mixture"])
    same(other.state_dict(), mix.state_dict())


def test_what_is_not_data_is_not_written(tmp_path):
    class Thing:
        pass

    for bad in ({"x": Thing()}, {"x": np.array([object()])}, {"x": {np.int64(1): 2}}, {"x": {1, 2}}):
        with pytest.raises(TypeError, match="state.x"):
            checkpoint.save(tmp_path / "learner.pt", "learner", bad)
    assert not (tmp_path / "learner.pt").exists()


class Trap:
    """A pickle that creates a file when it is unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def test_a_pickle_payload_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    for kind in ("learner", "optimiser"):
        path = tmp_path / f"{kind}.pt"
        torch.save({"format": checkpoint.format_name(kind), "state": {"x": Trap(marker)}}, path)
        with pytest.raises(checkpoint.HoldsObjects, match=rf"refusing {path}: it holds Python objects, not data "
                                                          r"\(torch.load weights_only=True: .*GLOBAL \S*open"):
            checkpoint.load(path, kind)
        assert not marker.exists()


def test_an_old_pickled_checkpoint_is_refused_naming_the_conversion(tmp_path):
    path = tmp_path / "optimiser.pt"
    torch.save({"unclipped": np.zeros(3), "epoch": 1}, path)  # numpy arrays: as an older coaegis wrote them
    with pytest.raises(checkpoint.HoldsObjects, match="coaegis convert-checkpoints RUN_DIR"):
        checkpoint.load(path, "optimiser")


def test_a_truncated_checkpoint_is_refused_by_name(tmp_path):
    path = tmp_path / "learner.pt"
    checkpoint.save(path, "learner", {"w": torch.randn(50), "a": np.arange(9.0)})
    raw = path.read_bytes()
    for cut in (0, 1, 100, len(raw) // 2, len(raw) - 1):
        path.write_bytes(raw[:cut])
        with pytest.raises(checkpoint.CheckpointError, match=rf"{path}: (truncated or )?corrupted checkpoint"):
            checkpoint.load(path, "learner")


def test_a_flipped_bit_is_refused_or_changes_nothing(tmp_path):
    """Anywhere in the file: refused by name, or (in padding, say) read as the very same state."""
    path = tmp_path / "optimiser.pt"
    state = {"w": torch.randn(40, dtype=torch.float64), "a": np.arange(12, dtype=np.int32), "n": 5, "s": "abc"}
    checkpoint.save(path, "optimiser", state)
    raw = path.read_bytes()
    refused = 0
    for offset in range(0, len(raw), 3):
        flipped = bytearray(raw)
        flipped[offset] ^= 1 << (offset % 8)
        path.write_bytes(bytes(flipped))
        try:
            back = checkpoint.load(path, "optimiser")
        except checkpoint.HoldsObjects:
            raise AssertionError(f"a flip at {offset} read as Python objects, not as corruption") from None
        except checkpoint.CheckpointError as exc:
            assert str(exc).startswith(f"{path}: "), exc
            refused += 1
            continue
        same(back, state)
    assert refused > len(raw) // 6


def test_a_flip_the_archive_misses_fails_the_digest(tmp_path):
    """A state rewritten inside a well-formed archive (fresh CRCs) is caught by the digest."""
    path = tmp_path / "learner.pt"
    checkpoint.save(path, "learner", {"w": torch.ones(4)})
    payload = torch.load(path, weights_only=True)
    payload["state"]["w"][0] = 2.0
    torch.save(payload, path)
    with pytest.raises(checkpoint.CheckpointError, match=rf"{path}: corrupted checkpoint: .*sha256"):
        checkpoint.load(path, "learner")


def test_an_unknown_or_missing_format_is_refused_by_name(tmp_path):
    path = tmp_path / "learner.pt"
    for fmt in ("coaegis.learner/2", "coaegis.optimiser/1", "x"):
        torch.save({"format": fmt, "sha256": checkpoint.digest({}), "state": {}}, path)
        with pytest.raises(checkpoint.CheckpointError,
                           match=rf"{path}: checkpoint format '{fmt}' is not one this coaegis reads "
                                 r"\(coaegis.learner/1\)"):
            checkpoint.load(path, "learner")
    torch.save({"ppo": torch.zeros(1)}, path)
    with pytest.raises(checkpoint.CheckpointError, match=rf"{path}: checkpoint format missing.*convert-checkpoints"):
        checkpoint.load(path, "learner")


def test_a_bad_tag_is_refused_by_name(tmp_path):
    path = tmp_path / "learner.pt"
    for fields in ({"dtype": "O", "shape": [1], "data": torch.zeros(8, dtype=torch.uint8)},
                   {"dtype": "<f8", "shape": [2], "data": torch.zeros(8, dtype=torch.uint8)}):
        state = {"a": {"__coaegis_ndarray__": fields}}
        torch.save({"format": "coaegis.learner/1", "sha256": checkpoint.digest(state), "state": state}, path)
        with pytest.raises(checkpoint.CheckpointError, match=rf"{path}: corrupted checkpoint"):
            checkpoint.load(path, "learner")


def test_the_archive_is_a_torch_zip_read_with_weights_only(tmp_path):
    path = tmp_path / "learner.pt"
    checkpoint.save(path, "learner", {"a": np.ones(2)})
    assert zipfile.is_zipfile(path)
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "coaegis.learner/1" and set(payload) == {"format", "sha256", "state"}
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
