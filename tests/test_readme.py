"""The README's examples work as written: its Python blocks (and docs/python-api.md's) run, its commands
run or parse with the real argument parsers, and its test command is the one CI runs.

Python blocks run in a subprocess of this interpreter (the venv's python), so the JAX settings a block
changes stay in it. ``bpmjax run`` examples run as written, into a temporary --out. A command that needs
what another takes minutes to make (``bpmjax ucs --config runs/calibration/calibrated.toml``: the output
of the 11-minute fit) and the fit itself are parsed by the command's own parser, not run.
"""
import argparse
import importlib
import math
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]  # {"bpmjax": "bpmjax.cli:main", "bpmjax-calibrate": "calibrate.cli:main"}
VENV_BIN = ".venv/bin/"
NUMBER = r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?"


def fenced(text: str, lang: str) -> list:
    """The bodies of the ```lang blocks of a Markdown text."""
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)


def inline_commands(text: str) -> list:
    """The inline code spans of a Markdown text (outside its fenced blocks) that are command lines of ours."""
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    spans = re.findall(r"`([^`\n]+)`", prose)
    commands = [s for s in spans if s.split()[0].removeprefix(VENV_BIN) in SCRIPTS and len(s.split()) > 1]
    return list(dict.fromkeys(commands))  # each once, in order


def parser_of(script: str) -> argparse.ArgumentParser:
    """The real parser of one of our commands (``build_parser`` beside its entry point)."""
    module = SCRIPTS[script.removeprefix(VENV_BIN)].split(":")[0]
    return importlib.import_module(module).build_parser()


def parse(line: str) -> argparse.Namespace:
    words = shlex.split(line)
    try:
        return parser_of(words[0]).parse_args(words[1:])
    except SystemExit as e:  # argparse: the message is on stderr
        raise AssertionError(f"README command does not parse: {line}") from e


def subcommands(script: str) -> set:
    parser = parser_of(script)
    return {c for a in parser._actions if isinstance(a, argparse._SubParsersAction) for c in a.choices}


def set_up_lines() -> list:
    """The command lines of the README's set-up block (comments left out)."""
    section = README.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    (block,) = fenced(section, "bash")
    return [line for line in block.splitlines() if line.strip() and not line.lstrip().startswith("#")]


# ------------------------------------------------------------------------------------------ Python blocks
BLOCKS = [(name, k, code) for name in ("README.md", "docs/python-api.md")
          for k, code in enumerate(fenced((ROOT / name).read_text(), "python"))]


def test_the_readme_and_the_api_doc_have_python_blocks():
    assert {name for name, _, _ in BLOCKS} == {"README.md", "docs/python-api.md"}


@pytest.mark.parametrize("name, k, code", BLOCKS, ids=[f"{name}-{k}" for name, k, _ in BLOCKS])
def test_python_block_runs_and_prints_finite_numbers(name, k, code, tmp_path):
    script = tmp_path / "block.py"
    script.write_text(code)
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, f"{name} block {k} failed:\n{p.stderr}"
    numbers = re.findall(NUMBER, p.stdout)
    assert numbers, f"{name} block {k} printed no number: {p.stdout!r}"
    assert all(math.isfinite(float(x)) for x in numbers), p.stdout
    assert not re.search(r"\b(nan|inf)\b", p.stdout, re.I), p.stdout


# ------------------------------------------------------------------------------------------ commands
def test_the_set_up_test_command_is_what_ci_runs():
    """CI (.ci/run) activates .venv and then runs its last line: the README's second command, less the
    .venv/bin/ that the activation stands for."""
    ci = (ROOT / ".ci" / "run").read_text()
    assert ". .venv/bin/activate" in ci.splitlines()
    ci_last = [line for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")][-1]
    install, test = set_up_lines()
    assert test == VENV_BIN + ci_last


def test_the_main_job_command_parses():
    """The fit takes minutes: its command line is parsed by bpmjax-calibrate's own parser, with the
    --resume and --overwrite the README names, and its install step names an extra that exists."""
    install, _ = set_up_lines()
    venv, pip, fit = (part.strip() for part in install.split("&&"))
    assert venv == "python3 -m venv .venv"
    words = shlex.split(pip)
    assert words[:3] == [VENV_BIN + "pip", "install", "-e"]
    extras = re.fullmatch(r"\.\[(.*)\]", words[3]).group(1).split(",")
    assert set(extras) <= set(PYPROJECT["project"]["optional-dependencies"])
    assert shlex.split(fit)[0] == VENV_BIN + "bpmjax-calibrate"
    args = parse(fit)
    assert (args.command, args.func.__name__, args.out) == ("fit", "_cmd_fit", "runs/calibration")
    assert not args.resume and not args.overwrite
    assert "`--resume`" in README and "`--overwrite`" in README
    assert parse(fit + " --resume").resume and parse(fit + " --overwrite").overwrite


COMMANDS = inline_commands(README)


def test_the_readme_names_its_commands():
    assert any(shlex.split(c)[1:2] == ["run"] for c in COMMANDS)
    assert any(shlex.split(c)[1:2] == ["ucs"] for c in COMMANDS)


@pytest.mark.parametrize("line", [c for c in COMMANDS if len(c.split()) == 2])
def test_named_subcommand_exists(line):
    script, sub = line.split()
    assert sub in subcommands(script), line


@pytest.mark.parametrize("line", [c for c in COMMANDS if len(c.split()) > 2])
def test_command_example_parses(line):
    # `bpmjax ucs --config runs/calibration/calibrated.toml` needs the fit's output (minutes): parsed only;
    # that a fit's calibrated.toml loads as a UCS config is tests/test_calibrate.py's (a stand-in fit)
    args = parse(line)
    assert args.command == shlex.split(line)[1]


@pytest.mark.parametrize("line", [c for c in COMMANDS if shlex.split(c)[1] == "run" and len(c.split()) > 2])
def test_run_example_runs_as_written(line, tmp_path):
    """``bpmjax run SCENE --out DIR`` as the README writes it, from the repository root, into a temporary
    --out: exit 0, and run.xdmf beside a complete run.h5."""
    words = shlex.split(line)
    out = words.index("--out") + 1
    words[out] = str(tmp_path / "out")
    exe = Path(sys.executable).parent / words[0].removeprefix(VENV_BIN)  # this venv's entry point
    p = subprocess.run([str(exe), *words[1:], "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "out" / "run.xdmf").stat().st_size > 0
    with h5py.File(tmp_path / "out" / "run.h5") as f:
        assert f.attrs["status"] == "complete"
