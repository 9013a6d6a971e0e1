"""CI can never pass the kernel tests by skipping: the build and the tests both insist."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

from cloudvslam.kernels import native as native_module

SETUP = Path(__file__).resolve().parents[2] / "setup.py"


def test_setup_requires_the_extension_only_when_asked():
    setup = runpy.run_path(str(SETUP), run_name="setup_under_test")  # defines, does not build
    names = [extension[0] for extension in setup["EXTENSIONS"]]
    assert names == ["kernels._hamming", "kernels._probed", "_pose_kernels"]
    for extension in setup["EXTENSIONS"]:

        def make(environment, extension=extension):
            return setup["native_extension"](*extension, environment=environment)

        assert make({}).optional is True  # machines without a compiler
        assert make({"CLOUDVSLAM_REQUIRE_NATIVE": "0"}).optional is True
        assert make({"CLOUDVSLAM_REQUIRE_NATIVE": "1"}).optional is False


def test_a_missing_extension_skips_locally_and_fails_under_ci(
    monkeypatch, pytestconfig, kernel_available
):
    monkeypatch.setattr(native_module, "_hamming", None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="native Hamming kernel"):
        kernel_available("native")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true"):
        kernel_available("native")
