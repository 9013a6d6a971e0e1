"""describe_kernels() against facts gathered independently, and the doctor command on it."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from cloudvslam.cli.doctor import doctor
from cloudvslam.kernels import KERNELS, make_kernel
from cloudvslam.kernels import native as native_module
from cloudvslam.kernels import report as report_module
from cloudvslam.kernels.report import SIMD_FLAGS, describe_kernels

CPUINFO = Path("/proc/cpuinfo")


def cpuinfo_first(key: str) -> str | None:
    """The value of the first `key :` line of /proc/cpuinfo, None without one."""
    if not CPUINFO.is_file():
        return None
    for line in CPUINFO.read_text().splitlines():
        if line.split(":")[0].strip() == key:
            return line.split(":", 1)[1].strip()
    return None


def test_cpu_model_and_flags_are_those_of_proc_cpuinfo():
    report = describe_kernels()
    assert report.architecture == platform.machine()
    model = cpuinfo_first("model name")
    if model is not None:
        assert report.cpu_model == model
    listed = (cpuinfo_first("flags") or cpuinfo_first("Features") or "").split()
    assert report.simd_flags == tuple(flag for flag in SIMD_FLAGS if flag in listed)


def test_native_paths_and_the_choice_of_auto(monkeypatch):
    monkeypatch.delenv(native_module.PATH_ENVIRONMENT_VARIABLE, raising=False)
    report = describe_kernels()
    assert report.native_built == KERNELS["native"].is_available()
    assert report.native_paths == native_module.supported_paths()
    assert report.available_kernels == tuple(
        name for name, kernel in KERNELS.items() if kernel.is_available()
    )
    auto = make_kernel("auto")
    assert report.auto_kernel == auto.name
    if report.native_built:
        assert report.native_path == report.native_paths[0]
    assert report.forced_path is None
    assert report.forced_path_error is None


def test_vector_flags_agree_with_the_native_paths():
    # The C code asks the CPU itself (cpuid); /proc/cpuinfo is the kernel's view of it.
    report = describe_kernels()
    if not report.native_built:
        pytest.skip("the native kernel is not built")
    flags = set(report.simd_flags)
    assert ("avx2" in report.native_paths) == ("avx2" in flags)
    assert ("popcnt" in report.native_paths) == ("popcnt" in flags)
    avx512 = {"avx512f", "avx512_vpopcntdq", "avx512_vbmi2"} <= flags
    assert ("avx512" in report.native_paths) == avx512
    if platform.machine() == "aarch64":
        assert "neon" in report.native_paths


def test_forced_path_is_reported(monkeypatch, kernel_available):
    kernel_available("native")
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "scalar")
    report = describe_kernels()
    assert report.forced_path == "scalar"
    assert report.native_path == "scalar"
    assert report.forced_path_error is None
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "sse9")
    report = describe_kernels()
    assert report.forced_path == "sse9"
    assert report.native_path is None
    assert "'sse9'" in report.forced_path_error


def test_without_cpuinfo_the_platform_names_the_cpu(monkeypatch, tmp_path):
    monkeypatch.setattr(report_module, "CPUINFO", tmp_path / "missing")
    report = describe_kernels()
    assert report.simd_flags == ()
    assert report.cpu_model == (platform.processor() or platform.machine() or "unknown")


def doctor_app() -> typer.Typer:
    app = typer.Typer()
    app.command()(doctor)
    return app


def test_doctor_prints_the_report_as_json(monkeypatch):
    monkeypatch.delenv(native_module.PATH_ENVIRONMENT_VARIABLE, raising=False)
    result = CliRunner().invoke(doctor_app(), ["--json"])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.output)
    report = describe_kernels()
    assert printed["cpu_model"] == report.cpu_model
    assert printed["native_paths"] == list(report.native_paths)
    assert printed["auto_kernel"] == report.auto_kernel
    assert printed["simd_flags"] == list(report.simd_flags)


def test_doctor_prints_a_table(monkeypatch):
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "sse9")
    result = CliRunner().invoke(doctor_app(), [])
    assert result.exit_code == 0, result.output
    report = describe_kernels()
    assert report.cpu_model in result.output
    assert "auto picks" in result.output
    assert "sse9" in result.output
    for path in report.native_paths:
        assert path in result.output
