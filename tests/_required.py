"""Capabilities CI must have: a test that needs one fails when it is missing, unless an explicit
COAEGIS_SKIP_... variable says why it may skip (as COAEGIS_SKIP_BROWSER does for the browser
tests), so that a green run never hides a test that did not run."""

from __future__ import annotations

import os

import pytest


def require(what: str, missing: str | None, variable: str) -> None:
    """Return if `missing` is None; else skip when `variable` is set (its value is the reason),
    and fail otherwise, saying what is missing and how to skip on purpose."""
    if missing is None:
        return
    reason = os.environ.get(variable, "").strip()
    if reason:
        pytest.skip(f"{what}: {missing} ({variable}={reason})")
    pytest.fail(f"{what} cannot run: {missing}. Install what it needs, or set {variable}=<why> to skip it "
                f"deliberately.", pytrace=False)
