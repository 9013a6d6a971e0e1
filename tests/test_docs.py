"""The docs run: every shell block of README.md and docs/*.md runs here, with bash, as a user
would type it, or says in the doc itself (a visible sentence just before it) why it does not.

A doc names its data once, in a settings block, its first block to run (``DATA=...``, the
frames of the map and of the queries, the ROS master's port). The test sets those variables
itself: DATA is a synthetic room of its own (``doc_scene``: two laps of 3 s, 320 x 240 at
10 Hz), so that the commands take seconds. A block that does not run is preceded by a line

    *Not run by tests/test_docs.py: REASON.*

(the sentence is both what a reader sees and the marker this test reads): another machine,
other hardware or software, a long benchmark, a command that installs the machine or runs
until stopped. The commands of those blocks are still checked against the CLI (their
subcommands and option names exist).
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from testing.processes import free_port

REPOSITORY = Path(__file__).resolve().parents[1]
# Where the tests read 7-Scenes from (tests/conftest.py's default): where the docs' DATA points.
SEVEN_SCENES = REPOSITORY.parent / "shared" / "datasets" / "7scenes_redkitchen"
SHELL_LANGUAGES = {"bash", "sh", "shell", "console"}
NOT_RUN = re.compile(r"^\*Not run by tests/test_docs\.py: (?P<reason>[^*]+)\*$")
SETTING = re.compile(r"^(?P<name>[A-Z][A-Z0-9_]*)=(?P<value>\S+)(\s+#.*)?$")
# Docs other people are rewriting now; their blocks get run or marked when they land.
PENDING: dict[str, str] = {}  # a doc being rewritten -> why its blocks are not checked yet
# What a doc's settings block may set: the user's values there, the test's in doc_settings.
SETTING_NAMES = ("DATA", "MAP_FRAMES", "QUERY_FRAMES", "ROS_PORT")


# The docs' test data: the synthetic room, two laps of 3 s at 10 Hz and 320 x 240 (60 frames,
# rendered in about 2 s): `cloudvslam synth scene/ --laps 2 --width 320 --height 240 --fps 10
# --lap-seconds 3`, as README.md shows it. Real-time playback of a lap takes 3 s.
LAP_FRAMES = 30


@pytest.fixture(scope="module")
def doc_scene(tmp_path_factory) -> Path:
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings.at_size(320, 240, scene="room", fps=10.0, lap_seconds=3.0, laps=2)
    folder = tmp_path_factory.mktemp("docs") / "room"
    summary = synthesize(folder, settings, workers=1)
    assert list(summary.lap_start_indices) == [0, LAP_FRAMES]
    return folder


def doc_settings(scene: Path) -> dict[str, str]:
    """The test's values of the docs' settings: the room's first lap builds the map, every
    2nd frame of the second lap is a query; a ROS 1 master on a port nobody uses."""
    return {
        "DATA": str(scene),
        "MAP_FRAMES": f"0:{LAP_FRAMES}",
        "QUERY_FRAMES": f"{LAP_FRAMES}:{2 * LAP_FRAMES}:2",
        "ROS_PORT": str(free_port("127.0.0.1")),
    }


@dataclass(frozen=True)
class Block:
    """One fenced block of a doc."""

    doc: str  # relative to the repository
    line: int  # of the opening fence
    language: str
    text: str
    not_run: str | None  # the reason the doc gives, if it is not run

    @property
    def where(self) -> str:
        return f"{self.doc}:{self.line}"

    @property
    def settings(self) -> dict[str, str] | None:
        """The variables a settings block sets (every line ``NAME=value``), else None."""
        lines = [line for line in self.text.splitlines() if line.strip()]
        found = [SETTING.match(line) for line in lines if not line.lstrip().startswith("#")]
        if not found or not all(found):
            return None
        return {match["name"]: match["value"] for match in found if match}


def documents() -> list[str]:
    docs = sorted(path.relative_to(REPOSITORY).as_posix() for path in REPOSITORY.glob("docs/*.md"))
    return ["README.md", *docs]


def shell_blocks(doc: str) -> list[Block]:
    """The shell blocks of ``doc``, each with the not-run reason of the line before it."""
    lines = (REPOSITORY / doc).read_text().splitlines()
    blocks: list[Block] = []
    index = 0
    while index < len(lines):
        opening = re.match(r"^```(\S*)\s*$", lines[index])
        if not opening:
            index += 1
            continue
        end = next(
            (k for k in range(index + 1, len(lines)) if lines[k].startswith("```")), len(lines)
        )
        before = next((lines[k] for k in range(index - 1, -1, -1) if lines[k].strip()), "")
        marked = NOT_RUN.match(before.strip())
        if opening[1] in SHELL_LANGUAGES:
            blocks.append(
                Block(
                    doc,
                    index + 1,
                    opening[1],
                    "\n".join(lines[index + 1 : end]),
                    marked["reason"].strip() if marked else None,
                )
            )
        index = end + 1
    return blocks


def untagged_fences(doc: str) -> list[int]:
    """The lines of opening fences without a language (a command there would escape the test)."""
    lines = (REPOSITORY / doc).read_text().splitlines()
    fences = [number for number, line in enumerate(lines, 1) if line.startswith("```")]
    return [number for number in fences[::2] if lines[number - 1].strip() == "```"]


def runnable(doc: str) -> list[Block]:
    return [block for block in shell_blocks(doc) if block.not_run is None]


def test_every_doc_block_runs_or_says_why():
    problems = []
    for doc in documents():
        if doc in PENDING:
            continue
        problems.extend(
            f"{doc}:{line}: a block needs its language (text, bash...)"
            for line in untagged_fences(doc)
        )
        blocks = shell_blocks(doc)
        for block in blocks:
            if block.not_run is not None and len(block.not_run.split()) < 3:
                problems.append(f"{block.where}: say why it is not run, in a sentence")
            if block.not_run is None and block.settings is None and "../shared/" in block.text:
                problems.append(f"{block.where}: names the data itself; use $DATA")
        settings = [block for block in blocks if block.settings is not None]
        first = next((block for block in blocks if block.not_run is None), None)
        if any("$DATA" in block.text for block in blocks) and (
            first is None or first.settings is None
        ):
            problems.append(f"{doc}: uses $DATA, but its first block to run does not set it")
        for block in settings:
            unknown = set(block.settings or {}) - set(SETTING_NAMES)
            if unknown:
                problems.append(f"{block.where}: sets {sorted(unknown)}, unknown to this test")
            data = (block.settings or {}).get("DATA")
            if data is not None and (REPOSITORY / data).resolve() != SEVEN_SCENES.resolve():
                problems.append(f"{block.where}: DATA={data} is not the tests' {SEVEN_SCENES}")
    assert not problems, "\n".join(problems)


SHELL_WORDS = {"do", "then", "else", "exec", "time", "!", "{", "("}


def cloudvslam_commands(text: str) -> list[list[str]]:
    """The words of every ``cloudvslam`` command in a shell block (after the program name)."""
    commands: list[list[str]] = []
    for line in text.replace("\\\n", " ").splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|()")
        lexer.whitespace_split = True
        lexer.commenters = "#"
        current: list[str] = []
        for token in [*lexer, ";"]:
            if token and set(token) <= set(";&|()"):
                while current and current[0] in SHELL_WORDS:
                    current.pop(0)
                if current and Path(current[0]).name == "cloudvslam":
                    commands.append(current[1:])
                current = []
            else:
                current.append(token)
    return commands


@functools.cache
def cli_tree():
    """The click command of the ``cloudvslam`` app (built once: it takes a while)."""
    import typer.main

    from cloudvslam.cli import app

    return typer.main.get_command(app)


def unknown_words(words: list[str]) -> list[str]:
    """The subcommand or option names in ``words`` that the CLI does not have."""
    command = cli_tree()
    words = [word.strip("[]") for word in words]
    while words and words[0] in getattr(command, "commands", {}):
        command = command.commands[words.pop(0)]
    if getattr(command, "commands", None):
        return [f"no command {words[0] if words else '(none)'}"]
    known = {"--help"} | {
        name
        for parameter in command.params
        for name in (*parameter.opts, *parameter.secondary_opts)
    }
    unknown = []
    for word in words:
        if word == "--ros-args":
            break  # the rest is ROS's
        if word.startswith("-") and word.split("=")[0] not in known:
            unknown.append(word)
    return unknown


def test_every_command_in_the_docs_exists_with_its_options():
    """Blocks that do not run as well: their commands and options are the CLI's."""
    problems = []
    checked = 0
    for doc in documents():
        if doc in PENDING:
            continue
        for block in shell_blocks(doc):
            for words in cloudvslam_commands(block.text):
                checked += 1
                unknown = unknown_words(words)
                if unknown:
                    problems.append(f"{block.where}: cloudvslam {' '.join(words)}: {unknown}")
    assert checked > 40
    assert not problems, "\n".join(problems)


def test_the_command_check_sees_a_renamed_option():
    text = "for k in 0 1; do cloudvslam ros worker --id $k --db m.db & done\n"
    text += ".venv/bin/cloudvslam localize x --db m.db \\\n    --out r --frame 0:5  # a typo\n"
    commands = cloudvslam_commands(text)
    assert commands[0] == ["ros", "worker", "--id", "$k", "--db", "m.db"]
    assert [unknown_words(words) for words in commands] == [[], ["--frame"]]
    assert unknown_words(["db", "frobnicate"]) == ["no command frobnicate"]


def test_the_marker_finds_what_it_should(tmp_path, monkeypatch):
    """The parser itself, on a doc made here: a marked block, a settings block, a command."""
    doc = tmp_path / "docs" / "example.md"
    doc.parent.mkdir()
    doc.write_text(
        "# Example\n\n```bash\nDATA=../shared/datasets/7scenes_redkitchen  # yours\n```\n\n"
        "*Not run by tests/test_docs.py: needs two machines.*\n\n```sh\nssh robot\n```\n\n"
        "Not a marker.\n\n```bash\ncloudvslam db info map.db\n```\n\n```text\n$ ls\n```\n"
        "\n```\nuntagged\n```\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "REPOSITORY", tmp_path)
    blocks = shell_blocks("docs/example.md")
    assert [(block.line, block.not_run) for block in blocks] == [
        (3, None),
        (9, "needs two machines."),
        (15, None),
    ]
    assert blocks[0].settings == {"DATA": "../shared/datasets/7scenes_redkitchen"}
    assert blocks[2].settings is None
    assert untagged_fences("docs/example.md") == [23]


def doc_script(doc: str, settings: dict[str, str]) -> str:
    """One bash script of the doc's runnable blocks, in order, its settings replaced by the
    test's; each block announces itself on stderr (the last one named is the one that failed)."""
    parts = ["set -euo pipefail"]
    for block in runnable(doc):
        parts.append(f"echo '>>> {block.where}' >&2")
        if block.settings is not None:
            parts.extend(f"{name}={value}" for name, value in settings.items())
        else:
            parts.append(block.text)
    return "\n".join(parts) + "\n"


RUN_DOCS = [doc for doc in documents() if doc not in PENDING and runnable(doc)]


def user_environment() -> dict[str, str]:
    """A user's shell: the venv's ``cloudvslam`` on PATH, no ROS settings of the test run's,
    and a ROS 2 domain of its own (other tests may run ROS 2 on this machine meanwhile)."""
    environment = {
        name: value
        for name, value in os.environ.items()
        if not name.startswith(("ROS_", "FASTDDS_", "FASTRTPS_", "PYTEST_"))
    }
    environment.update(
        PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        COLUMNS="120",
        ROS_DOMAIN_ID=str(1 + os.getpid() % 100),
    )
    return environment


def stop_session(shell: subprocess.Popen) -> None:
    """End the shell and whatever its blocks left running (its process group, which outlives
    the shell): SIGTERM, then SIGKILL to what is left after 15 s."""
    for sent in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(shell.pid, sent)
        give_up = time.monotonic() + 15
        while time.monotonic() < give_up:
            with contextlib.suppress(subprocess.TimeoutExpired):
                shell.wait(0.1)
            try:
                os.killpg(shell.pid, 0)
            except ProcessLookupError:
                return


@pytest.mark.parametrize("doc", RUN_DOCS)
def test_doc_runs(doc, doc_scene, tmp_path):
    script = tmp_path / "doc.sh"
    script.write_text(doc_script(doc, doc_settings(doc_scene)))
    work = tmp_path / "work"
    work.mkdir()
    # Output to files, not pipes: a node a block leaves running would hold a pipe open.
    with (tmp_path / "out.txt").open("w") as out, (tmp_path / "err.txt").open("w") as err:
        shell = subprocess.Popen(
            ["bash", str(script)],
            cwd=work,
            env=user_environment(),
            stdout=out,
            stderr=err,
            start_new_session=True,
        )
        try:
            code = shell.wait(timeout=300)
        finally:
            stop_session(shell)
    stdout, stderr = (tmp_path / "out.txt").read_text(), (tmp_path / "err.txt").read_text()
    announced = re.findall(r"^>>> (\S+)$", stderr, re.MULTILINE)
    assert code == 0, (
        f"{announced[-1] if announced else doc} failed (exit {code}):\n"
        f"{stdout[-3000:]}\n{stderr[-3000:]}"
    )
    assert announced == [block.where for block in runnable(doc)]
