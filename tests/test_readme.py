"""Every shell and Python example of README.md runs, on the CPU, at a reduced size.

The README's fenced blocks are read as they stand. A ``bash``/``sh``/``shell``/``console``
block runs command by command: ``torchpt`` commands in this process with the
documented flags that shrink them appended (:data:`REDUCED`: 1 spp at 16x16 for a
render, a few steps on tiny images for the training jobs), ``python`` commands as a
subprocess. A ``python`` block runs as written with ``torchpt.load_scene`` giving
16x16 scenes and ``torchpt.render`` at most 2 spp. Everything runs in a scratch folder
holding links to the repository's folders, so relative paths resolve and every output
lands there.

The line before a block may mark it, with a reason:

    <!-- readme-test: skip (needs CUDA) -->      never run here
    <!-- readme-test: slow (compiles for minutes) -->   run only with ``-m slow``

A failure names the README line of the block (and of the command in it).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHARED = ROOT.parent / "shared"

SHELL = {"bash", "sh", "shell", "console"}
PYTHON = {"python", "py", "python3"}
NOT_RUN = {"text", "yaml", "json", "toml", "ini", "diff", "markdown", "md"}  # data and diagrams
MARKS = {"skip", "slow"}
MARK = re.compile(r"^\s*<!--\s*readme-test:\s*(?P<kind>[\w-]+)\s*(?:\((?P<reason>[^)]*)\))?\s*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>```+|~~~+)\s*(?P<info>.*?)\s*$")

# Appended to a torchpt command of each subcommand: documented flags that make it quick
# (later options win, so they replace the README's own sizes). A subcommand not listed
# runs as written, as a subprocess with a time limit.
REDUCED: dict[str, list[str]] = {
    "render": ["--spp", "1", "--resolution", "16x16", "--no-progress"],
    "train-denoiser": ["--set", "data.resolution=12x12", "--set", "data.reference_spp=2", "--set", "data.input_spp=1",
                       "--set", "data.inputs_per_scene=1", "--set", "data.max_depth=2", "--set", "train.steps=2",
                       "--set", "train.crop=8", "--set", "train.batch=1"],
    "fit-materials": ["--set", "resolution=12x12", "--set", "max_depth=2", "--set", "target.spp=2",
                      "--set", "fit.steps=2", "--set", "fit.spp=2", "--set", "fit.preview_spp=1"],
    "bench": ["--no-plots"],
    "scenes": [],
    "denoise": [],
}
IN_PROCESS = set(REDUCED)
SUBPROCESS_LIMIT_S = 120


@dataclass(frozen=True)
class Block:
    """One fenced block: ``line`` is the README line of its opening fence (1-based),
    ``first`` the line of its first code line; ``mark``/``reason`` from the comment
    line before it ('' when unmarked)."""

    line: int
    first: int
    lang: str
    code: str
    mark: str = ""
    reason: str = ""

    @property
    def where(self) -> str:
        return f"README.md:{self.line}"


def parse_blocks(text: str) -> tuple[list[Block], list[str]]:
    """The fenced blocks of ``text`` and the problems found reading them (an unclosed
    fence, a mark that is not before a block, a mark without a reason)."""
    lines = text.splitlines()
    blocks, problems = [], []
    pending = None  # (line, kind, reason) of a mark waiting for its block
    i = 0
    while i < len(lines):
        m = MARK.match(lines[i])
        if m:
            if pending:
                problems.append(f"README.md:{pending[0]}: readme-test mark not followed by a fenced block")
            pending = (i + 1, m["kind"], (m["reason"] or "").strip())
            i += 1
            continue
        f = FENCE.match(lines[i])
        if not f:
            if lines[i].strip() and pending:
                problems.append(f"README.md:{pending[0]}: readme-test mark not followed by a fenced block")
                pending = None
            i += 1
            continue
        start, indent, fence = i, f["indent"], f["fence"]
        lang = f["info"].split()[0].lower() if f["info"] else ""
        body = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence[0] * len(fence)):
            line = lines[i]
            body.append(line[len(indent):] if line.startswith(indent) else line.lstrip())
            i += 1
        if i == len(lines):
            problems.append(f"README.md:{start + 1}: fenced block is never closed")
        kind, reason = (pending[1], pending[2]) if pending else ("", "")
        if pending:
            if kind not in MARKS:
                problems.append(f"README.md:{pending[0]}: unknown readme-test mark {kind!r}; "
                                f"use {' or '.join(sorted(MARKS))}")
            if not reason:
                problems.append(f"README.md:{pending[0]}: readme-test: {kind} needs a reason in parentheses, "
                                f"e.g. <!-- readme-test: {kind} (needs CUDA) -->")
        blocks.append(Block(start + 1, start + 2, lang, "\n".join(body), kind, reason))
        pending = None
        i += 1
    if pending:
        problems.append(f"README.md:{pending[0]}: readme-test mark not followed by a fenced block")
    return blocks, problems


BLOCKS, PROBLEMS = parse_blocks(README.read_text(encoding="utf-8"))
EXAMPLES = [b for b in BLOCKS if b.lang in SHELL | PYTHON]


def test_every_block_says_what_it_is_and_every_mark_gives_a_reason():
    problems = list(PROBLEMS)
    for b in BLOCKS:
        if b.lang not in SHELL | PYTHON | NOT_RUN:
            problems.append(f"{b.where}: fenced block with language {b.lang or '(none)'!r}: tag it bash or python "
                            f"(run by tests/test_readme.py), or text for what is not run")
        if b.mark and b.lang not in SHELL | PYTHON:
            problems.append(f"{b.where}: a readme-test mark on a {b.lang or 'untagged'} block, which is never run")
    assert not problems, "\n".join(problems)
    assert EXAMPLES, "README.md has no shell or Python example"


def test_the_parser_reads_marks_indents_and_bad_marks():
    text = ("x\n<!-- readme-test: skip (needs CUDA) -->\n```bash\ntorchpt render --device cuda\n```\n"
            "  ```python\n  import torchpt\n  ```\n<!-- readme-test: slow -->\n```bash\nls\n```\n"
            "<!-- readme-test: skip (orphan) -->\ntext\n```\nplain\n```\n")
    blocks, problems = parse_blocks(text)
    assert [(b.line, b.lang, b.mark, b.reason) for b in blocks] == [
        (3, "bash", "skip", "needs CUDA"), (6, "python", "", ""), (10, "bash", "slow", ""), (15, "", "", "")]
    assert blocks[1].code == "import torchpt" and blocks[1].first == 7
    assert problems == ["README.md:9: readme-test: slow needs a reason in parentheses, "
                        "e.g. <!-- readme-test: slow (needs CUDA) -->",
                        "README.md:13: readme-test mark not followed by a fenced block"]


def _params():
    for b in EXAMPLES:
        marks = [pytest.mark.slow] if b.mark == "slow" else []
        yield pytest.param(b, id=b.where, marks=marks)


@pytest.fixture
def scratch(tmp_path, monkeypatch) -> Path:
    """A working folder that sees the repository's folders (links) and keeps the outputs."""
    work = tmp_path / "work"
    work.mkdir()
    for entry in ROOT.iterdir():
        if entry.is_dir() and not entry.name.startswith(".") and entry.name not in ("out", "bench_out"):
            (work / entry.name).symlink_to(entry, target_is_directory=True)
    monkeypatch.chdir(work)
    return work


@pytest.mark.parametrize("block", list(_params()))
def test_readme_example_runs(block: Block, scratch, monkeypatch, capsys):
    if block.mark == "skip":
        pytest.skip(f"{block.where}: {block.reason}")
    if block.lang in PYTHON:
        _run_python(block, monkeypatch)
    else:
        _run_shell(block, capsys)


# ---------------------------------------------------------------------------- shell
def shell_commands(block: Block) -> list[tuple[int, list[str]]]:
    """(README line, argv) of each command of a shell block: continuation lines joined,
    comments dropped, ``&&`` / ``;`` split, a console block's ``$`` prompts stripped."""
    out, pending, pending_line = [], "", 0
    for k, raw in enumerate(block.code.splitlines()):
        line = raw
        if block.lang == "console":
            if not line.lstrip().startswith("$"):
                continue
            line = line.lstrip()[1:]
        if not pending:
            pending_line = block.first + k
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        words = shlex.split(pending + line, comments=True)
        pending = ""
        cmd: list[str] = []
        for w in words + [";"]:
            if w in ("&&", ";"):
                if cmd:
                    out.append((pending_line, cmd))
                cmd = []
            else:
                cmd.append(w)
    return out


def _subcommand(args: list[str]) -> str:
    from torchpt.cli import build_parser

    commands = build_parser().commands
    return args[0] if args and args[0] in commands and args[0] not in ("-h", "--help") else "render"


def _run_shell(block: Block, capsys) -> None:
    from torchpt.cli import main

    ran = 0
    for line, argv in shell_commands(block):
        where = f"README.md:{line} (block at line {block.line})"
        if any(w.startswith("../shared") for w in argv):
            if not SHARED.is_dir():
                print(f"{where}: not run, ../shared is not present")
                continue
            argv = [str(SHARED) + w[len("../shared"):] if w.startswith("../shared") else w for w in argv]
        if argv[0] == "torchpt":
            args = argv[1:]
            sub = _subcommand(args)
            full = args + REDUCED.get(sub, [])
            if sub in IN_PROCESS:
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    code = main(full)
                except SystemExit as e:  # argparse: a flag the command does not take
                    code = e.code
                except Exception as e:  # noqa: BLE001 - any failure of an example is reported by its line
                    pytest.fail(f"{where}: `{shlex.join(argv)}` raised {type(e).__name__}: {e}", pytrace=False)
                if code not in (0, None):
                    captured = capsys.readouterr()
                    pytest.fail(f"{where}: `{shlex.join(argv)}` (run as `torchpt {shlex.join(full)}`) exited "
                                f"{code}:\n{(captured.out + captured.err)[-2000:]}", pytrace=False)
                print(f"{where}: {time.perf_counter() - t0:.1f} s, {time.process_time() - c0:.1f} s of CPU time")
            else:
                _subprocess([sys.executable, "-m", "torchpt", *full], where, argv)
        elif argv[0] in ("python", "python3"):
            _subprocess([sys.executable, *argv[1:]], where, argv)
        else:
            pytest.fail(f"{where}: `{shlex.join(argv)}`: this test runs torchpt and python commands only; mark "
                        "the block <!-- readme-test: skip (why) --> if it is not for a CPU test run", pytrace=False)
        ran += 1
    if not ran:
        pytest.skip(f"{block.where}: every command needs ../shared, which is not present")


def _subprocess(cmd: list[str], where: str, argv: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=SUBPROCESS_LIMIT_S, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{where}: `{shlex.join(argv)}` ran over {SUBPROCESS_LIMIT_S} s; give its subcommand "
                    "reduced-size flags in REDUCED (tests/test_readme.py) or mark the block slow", pytrace=False)
    if done.returncode != 0:
        pytest.fail(f"{where}: `{shlex.join(argv)}` exited {done.returncode}:\n{(done.stdout + done.stderr)[-2000:]}",
                    pytrace=False)


# ---------------------------------------------------------------------------- python
def _run_python(block: Block, monkeypatch) -> None:
    import torchpt

    real_load, real_render = torchpt.load_scene, torchpt.render

    def small_scene(*args, **kwargs):
        scene = real_load(*args, **kwargs)
        scene.camera.width = scene.camera.height = 16
        return scene

    def few_samples(scene, spp=None, *args, **kwargs):
        return real_render(scene, min(spp or 2, 2), *args, **kwargs)

    monkeypatch.setattr(torchpt, "load_scene", small_scene)
    monkeypatch.setattr(torchpt, "render", few_samples)
    # Blank lines first, so that a traceback's line numbers are the README's.
    code = compile("\n" * (block.first - 1) + block.code, str(README), "exec")
    try:
        exec(code, {"__name__": "__readme__"})
    except Exception as e:  # noqa: BLE001 - any failure of an example is reported by its line
        import traceback

        tb = [f for f in traceback.extract_tb(e.__traceback__) if f.filename == str(README)]
        line = tb[-1].lineno if tb else block.line
        pytest.fail(f"README.md:{line} (block at line {block.line}): {type(e).__name__}: {e}", pytrace=False)
