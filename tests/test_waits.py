"""A service's wait on a live peer ends after round_timeout_s without progress, not after
round_timeout_s in all: `pump_until` with a progress count, on a real Zenoh session."""

import time

import pytest

from coaegis.services.runtime import ServiceError, StopFlag, pump_until

from test_one_learner import buses  # noqa: F401

pytestmark = pytest.mark.integration


def test_a_wait_that_sees_progress_outlasts_its_timeout_and_one_that_does_not_ends(buses):  # noqa: F811
    hub, _ = buses
    stop = StopFlag()
    start = time.monotonic()
    ticks = lambda: int((time.monotonic() - start) / 0.2)  # noqa: E731  (progress every 0.2 s)
    pump_until(hub, lambda event: None, lambda: time.monotonic() - start > 3.0, 1.0, "evaluation results", stop,
               progress=ticks)
    assert time.monotonic() - start > 3.0  # three times the timeout, with progress all along
    # progress that stops after 0.6 s: the wait ends 1 s later, naming what it waited for
    start = time.monotonic()
    with pytest.raises(ServiceError, match="timed out after 1 s waiting for evaluation results"):
        pump_until(hub, lambda event: None, lambda: False, 1.0, "evaluation results", stop,
                   progress=lambda: min(ticks(), 3))
    assert 1.5 <= time.monotonic() - start < 2.5
    # and without a progress count the limit runs from the start
    start = time.monotonic()
    with pytest.raises(ServiceError, match="waiting for evaluation results"):
        pump_until(hub, lambda event: None, lambda: False, 1.0, "evaluation results", stop)
    assert 1.0 <= time.monotonic() - start < 1.8
