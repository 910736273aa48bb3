"""What a new user meets first, one test per promise: the CLI answers ``--help``, ``--version`` and argument errors
at once (measured in subprocesses, as a ratio to ``python -c pass`` so that it holds on a loaded machine), and every
command and option the README documents exists and, where cheap, runs."""

import re
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interact.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
HEAVY = ("numpy", "scipy", "numba", "torch", "matplotlib", "pyarrow", "libsumo")


def _median_s(argv: list[str], repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(argv, capture_output=True, timeout=60, check=False)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def test_cli_imports_no_heavy_package():
    code = f"import sys, interact.cli; print([m for m in {HEAVY!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["plan", "--help"], ["bench", "--help"], ["plan"],
                                  ["plan", "x.json", "--planner", "nope"]])
def test_help_version_and_argument_errors_answer_in_under_a_second(args):
    """< 1 s on an idle machine: the bare interpreter start (``python -c pass``) takes 0.03-0.15 s, and the CLI may
    cost at most 5 times it (importing the planner took 25 times it, 3.6-4.6 s)."""
    bare = _median_s([sys.executable, "-c", "pass"])
    cli = _median_s([sys.executable, "-m", "interact.cli", *args])
    assert cli < 5 * bare, f"interact {' '.join(args)}: {cli:.2f} s against {bare:.2f} s for python -c pass"


@pytest.mark.parametrize("command", sorted(build_parser()._subparsers._group_actions[0].choices))
def test_every_command_explains_itself(command, capsys):
    """Every option of every command has a description; an option with a value states its default."""
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    parser = build_parser()._subparsers._group_actions[0].choices[command]
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"{command} {action.option_strings[0]} has no description"
            if action.default is not None and action.default is not False and not action.required:
                assert "default" in parser.formatter_class(command)._get_help_string(action), \
                    f"{command} {action.option_strings[0]} does not state its default"


def _readme_invocations() -> list[list[str]]:
    """Every ``interact ...`` the README shows (inline code and code blocks), as tokens."""
    spans = re.findall(r"`(interact [^`]+)`", README)
    blocks = [line.strip() for block in re.findall(r"```bash\n(.*?)```", README, re.S) for line in block.splitlines()]
    parts = [part.strip() for line in blocks for part in line.split("&&")]
    found = spans + [part for part in parts if part.startswith("interact")]
    return [shlex.split(s.replace("\\|", "|")) for s in found]


def _subparser(tokens: list[str]):
    choices = build_parser()._subparsers._group_actions[0].choices
    if len(tokens) < 2 or tokens[1].startswith("-") or tokens[1] == "COMMAND":
        return build_parser()
    parser = choices[tokens[1]]
    nested = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    if nested and len(tokens) > 2 and tokens[2] in nested[0].choices:
        return nested[0].choices[tokens[2]]
    return parser


def test_readme_documents_every_command_and_only_real_options():
    invocations = _readme_invocations()
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    shown = {t[1] for t in invocations if len(t) > 1 and not t[1].startswith("-") and t[1] != "COMMAND"}
    assert shown <= commands, f"the README names commands that do not exist: {shown - commands}"
    assert commands <= shown, f"commands the README does not document: {commands - shown}"
    for tokens in invocations:
        parser = _subparser(tokens)
        options = {o for a in parser._actions for o in a.option_strings}
        for token in tokens:
            flag = re.match(r"\[?(--?[a-z][a-z0-9-]*)", token)
            if flag:
                assert flag.group(1) in options, f"README: `{' '.join(tokens)}`: {flag.group(1)} is no option"


def _concrete(tokens: list[str]) -> bool:
    """A README invocation with arguments and no placeholder (SCENE, [--x], a|b, ...): it can be run as written. A
    bare ``interact plan`` in the prose names the command, it is no invocation."""
    text = " ".join(tokens)
    mention = len(tokens) == 2 and tokens[1] not in ("demo", "--help", "--version")
    return not mention and not re.search(r"[\[\]|<>]|\b[A-Z][A-Z_]+\b|\.\.\.", text)


def test_readme_examples_parse_and_the_quick_ones_run(tmp_path, monkeypatch, capsys):
    """Each concrete README command is accepted as written; those that take seconds run (the demo, benchmarks and
    training are run by their own tests)."""
    concrete = [t for t in _readme_invocations() if _concrete(t)]
    assert ["interact", "demo"] in concrete
    quick = {"plan", "scenarios", "--version", "--help"}
    monkeypatch.chdir(tmp_path)
    ran = 0
    for tokens in concrete:
        argv = [str(ROOT / t) if (ROOT / t).exists() and "/" in t else t for t in tokens[1:]]
        if not argv or argv[0] not in quick:
            try:
                build_parser().parse_args(argv)  # accepted as written
            except SystemExit:
                # Only a short mention in the prose (`interact bench --ray`) may name part of an invocation.
                assert len(tokens) <= 3, f"README: `{' '.join(tokens)}` is not accepted as written"
            continue
        try:
            code = main(argv)
        except SystemExit as done:  # --help / --version
            code = done.code
        assert code == 0, f"`{' '.join(tokens)}` exited {code}: {capsys.readouterr().err}"
        ran += 1
    assert ran >= 3


def test_output_piped_into_a_reader_that_stops_early_is_not_an_error():
    """``interact scenarios list | true``: the reader closes the pipe before reading; no error line, exit 0."""
    pipe = subprocess.run(f"{shlex.quote(sys.executable)} -m interact.cli scenarios list | true; "
                          f"{shlex.quote(sys.executable)} -m interact.cli scenarios list | head -1",
                          shell=True, capture_output=True, text=True, timeout=120)
    assert pipe.stdout.startswith("suite")
    assert "error" not in pipe.stderr.lower(), pipe.stderr
