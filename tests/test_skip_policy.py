"""PLUG_VLA_REQUIRE_ALL=1 (.ci/run) turns a skip for a missing simulator / renderer / client into a
failure naming it; other skips stay skips. Runs a throwaway test file through pytest (in process)
with this suite's conftest hook."""

from __future__ import annotations

import pytest

pytest_plugins = ["pytester"]

CASES = """
import pytest
from tests.conftest import missing

def test_missing_client():
    pytest.skip(missing("openpi-client venv"))

@pytest.mark.skipif(True, reason="SAPIEN cannot find a rendering device (no Vulkan); install Mesa >= 25")
def test_no_renderer():
    pass

def test_unrelated_skip():
    pytest.skip("only on macOS")
"""


@pytest.mark.parametrize("require", ["1", "0"])
def test_environment_skips_fail_under_require_all(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, require: str
) -> None:
    monkeypatch.setenv("PLUG_VLA_REQUIRE_ALL", require)
    pytester.makeconftest("from tests.conftest import pytest_runtest_makereport  # noqa: F401\n")
    pytester.makepyfile(test_cases=CASES)
    res = pytester.runpytest("-p", "no:cacheprovider", "-rs")
    out = res.stdout.str()
    if require == "1":
        res.assert_outcomes(failed=1, errors=1, skipped=1)  # the skipif fails at set-up: an error
        assert "PLUG_VLA_REQUIRE_ALL=1" in out and "openpi-client venv" in out and "SAPIEN" in out
        assert "only on macOS" in out  # still a skip
    else:
        res.assert_outcomes(skipped=3)
