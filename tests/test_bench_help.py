"""Every benchmark script (and bench/doc_figures.py) answers --help: `python -m bench.NAME
--help` is how the docs introduce them. One process runs them all (as `python -m` would, each
as ``__main__``), so that their imports are paid once."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(
    path.stem
    for path in (ROOT / "bench").glob("*.py")
    if path.stem not in ("__init__", "common") and "def main(" in path.read_text()
)
DRIVER = """
import contextlib, io, json, runpy, sys
answers = {}
for module in sys.argv[1:]:
    sys.argv = [module, "--help"]
    out = io.StringIO()
    code = None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            runpy.run_module(f"bench.{module}", run_name="__main__", alter_sys=True)
        except SystemExit as exit:
            code = exit.code
        except Exception as error:
            code = repr(error)
    answers[module] = [code, out.getvalue()]
print(json.dumps(answers))
"""


def test_every_bench_script_answers_help():
    assert {"bench_realtime", "bench_ros", "doc_figures"} <= set(SCRIPTS)
    done = subprocess.run(
        [sys.executable, "-c", DRIVER, *SCRIPTS],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    answers = json.loads(done.stdout.splitlines()[-1])
    assert sorted(answers) == SCRIPTS
    failures = {
        module: (code, output[-300:])
        for module, (code, output) in answers.items()
        if code not in (0, None) or "usage:" not in output
    }
    assert not failures, failures
