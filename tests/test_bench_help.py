"""Every benchmark script (and bench/doc_figures.py) answers --help: `python -m bench.NAME
--help` is how the docs introduce them."""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    path.stem
    for path in (ROOT / "bench").glob("*.py")
    if path.stem not in ("__init__", "common") and "def main(" in path.read_text()
)


def answer_help(module: str) -> tuple[str, int, str]:
    done = subprocess.run(
        [sys.executable, "-m", f"bench.{module}", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return module, done.returncode, done.stdout + done.stderr


def test_every_bench_script_answers_help():
    assert {"bench_realtime", "bench_ros", "doc_figures"} <= set(SCRIPTS)
    with ThreadPoolExecutor(max_workers=2) as pool:
        answers = list(pool.map(answer_help, SCRIPTS))
    failures = {
        module: (code, output[-300:])
        for module, code, output in answers
        if code != 0 or "usage:" not in output
    }
    assert not failures, failures
