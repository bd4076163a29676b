"""A missing capability fails its tests unless a COAEGIS_SKIP_... variable says why (tests/_required.py)."""

import pytest

from _required import require


def test_a_missing_capability_fails_unless_skipped_on_purpose(monkeypatch):
    monkeypatch.delenv("COAEGIS_SKIP_EXAMPLE", raising=False)
    require("example", None, "COAEGIS_SKIP_EXAMPLE")  # present: nothing happens
    with pytest.raises(pytest.fail.Exception, match="example cannot run: no widget.*COAEGIS_SKIP_EXAMPLE=<why>"):
        require("example", "no widget", "COAEGIS_SKIP_EXAMPLE")
    monkeypatch.setenv("COAEGIS_SKIP_EXAMPLE", "a laptop without widgets")
    with pytest.raises(pytest.skip.Exception, match=r"no widget \(COAEGIS_SKIP_EXAMPLE=a laptop without widgets\)"):
        require("example", "no widget", "COAEGIS_SKIP_EXAMPLE")
