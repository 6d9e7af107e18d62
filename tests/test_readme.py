"""The README says what the code does: its Python examples run as written (blocks starting
'# sketch' are skipped), its quick start names a console script, extras and commands that
exist, and every ``calperun`` command, option and choice it names is in the parser."""

import argparse
import importlib
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from calperun_plan import cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text(encoding="utf-8")
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)
RUNNABLE = [b for b in BLOCKS if not b.lstrip().startswith("# sketch")]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))

#: Old option names the CLI still accepts (hidden, with a warning); the README may still use
#: them, but they must resolve to the current option.
DEPRECATED = {"--data": "--dataset", "--quiet": "--no-progress",
              "--calibration-fraction": "--validation-fraction"}


def _options(parser):
    return {s: a for a in parser._actions for s in a.option_strings}


def _subcommands(parser):
    """Name -> parser of a command's own subcommands (``calperun ingest nuscenes``)."""
    return {name: p for a in parser._actions if isinstance(a, argparse._SubParsersAction)
            for name, p in a.choices.items()}


def _parser_options():
    """Command -> {option string -> argparse action} of the full parser, and command ->
    {subcommand -> its options} for commands that have subcommands."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    options = {name: _options(p) for name, p in sub.choices.items()}
    nested = {name: {s: _options(q) for s, q in _subcommands(p).items()}
              for name, p in sub.choices.items() if _subcommands(p)}
    return options, nested


OPTIONS, SUBCOMMAND_OPTIONS = _parser_options()


def _invocations():
    """Every ``calperun ...`` the README shows in code (spans, table cells, the shell block),
    as (where, words)."""
    found = []
    for n, line in enumerate(TEXT.splitlines(), 1):
        for span in re.findall(r"`([^`]*calperun [^`]*)`", line) or (
                [line] if "bin/calperun " in line else []):
            for part in span.split("&&"):
                match = re.search(r"(?:^|/|\s)calperun (.*)", part.strip())
                if match:
                    found.append((f"README.md:{n}: {part.strip()}", match.group(1).split()))
    return found


INVOCATIONS = _invocations()


def test_readme_shows_every_command():
    assert {words[0] for _, words in INVOCATIONS} == set(OPTIONS)


@pytest.mark.parametrize(("where", "words"), INVOCATIONS,
                         ids=[w.split(": ")[0] for w, _ in INVOCATIONS])
def test_every_command_option_and_choice_in_the_readme_exists(where, words):
    command, *rest = words
    assert command in OPTIONS, f"{where}: no command {command!r}"
    options = OPTIONS[command]
    if command in SUBCOMMAND_OPTIONS:
        assert rest and rest[0] in SUBCOMMAND_OPTIONS[command], \
            f"{where}: calperun {command} needs one of {sorted(SUBCOMMAND_OPTIONS[command])}"
        options, rest = SUBCOMMAND_OPTIONS[command][rest[0]], rest[1:]
    for i, word in enumerate(rest):
        flag = word.strip("[]")
        if not flag.startswith("--"):
            continue
        if flag in DEPRECATED:
            assert DEPRECATED[flag] in options, where
            assert options[flag].dest == options[DEPRECATED[flag]].dest, where
        assert flag in options, f"{where}: calperun {command} has no option {flag}"
        action = options[flag]
        value = rest[i + 1].strip("[]") if i + 1 < len(rest) else ""
        # A literal value (lower case) must be among the choices; PATH, N, ... are
        # placeholders.
        if action.choices is not None and value and not value.startswith("--") \
                and value != "\\|" and value == value.lower() and value != "...":
            for choice in value.split("\\|"):
                assert choice in action.choices, f"{where}: {choice!r} not a {flag} choice"


def test_quick_start_names_what_exists():
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", TEXT, flags=re.S).group(1)
    commands = [shlex.split(c) for line in block.splitlines() for c in line.split("&&")]
    scripts = PYPROJECT["project"]["scripts"]
    extras = PYPROJECT["project"]["optional-dependencies"]
    seen = set()
    for words in commands:
        program = Path(words[0]).name
        if program == "pip":  # pip install -e '.[test]': the extra exists and has pytest
            extra = re.fullmatch(r"\.\[(\w+)\]", words[-1]).group(1)
            assert any(d.startswith("pytest") for d in extras[extra])
        elif program == "python" and words[1:3] == ["-m", "pytest"]:
            assert any(d.startswith("pytest") for d in extras["test"])
        elif program in scripts:  # the console script is the CLI's entry point
            module, _, name = scripts[program].partition(":")
            assert getattr(importlib.import_module(module), name) is cli.main
            args = cli.build_parser().parse_args(words[1:])
            assert args.func is cli.command_modules()[words[1]].run
        seen.add(program)
    assert {"pip", "python", "calperun"} <= seen


def test_readme_has_runnable_examples():
    assert len(RUNNABLE) >= 2
    # Each runnable block imports only names the packages export.
    for block in RUNNABLE:
        for module, names in re.findall(r"^from ([\w.]+) import ([^\n]+)$", block, flags=re.M):
            imported = importlib.import_module(module)
            for name in (n.strip() for n in names.split(",")):
                assert hasattr(imported, name), f"{module}.{name}"


@pytest.mark.parametrize("index", range(len(RUNNABLE)))
def test_readme_example_runs(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(RUNNABLE[index], f"README.md python block {index}", "exec"), {})
    out = capsys.readouterr().out
    assert out.strip()  # every example prints what it shows
    for word in ("nan", "Traceback"):
        assert word not in out
