"""The README's and the docs' code blocks run as written.

Every ```python block runs, each file's blocks in order in one namespace, in a scratch folder.
Every ```sh line that is a `koopfast` command runs through the command-line entry point in that
folder. The other commands (set-up, benches, examples) take minutes and run in CI or by hand, so
here each must name something that exists: a make target, a script, a cargo bench. Blocks in any
other language fail the test, so no code block goes unchecked.
"""

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)


def blocks(path: Path, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang == language]


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_code_blocks_are_python_or_commands(path):
    languages = {lang for lang, _ in FENCE.findall(path.read_text())}
    assert languages <= {"python", "sh"}, f"{path.name}: fences other than python and sh: {languages}"


@pytest.mark.parametrize("path", [p for p in FILES if blocks(p, "python")], ids=lambda p: p.name)
def test_python_blocks_run(path, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks(path, "python"):
        exec(compile(block, str(path), "exec"), namespace)
    assert capsys.readouterr().out, f"{path.name}: its examples print what they show"


def _commands(path: Path) -> list[list[str]]:
    lines = [line.split("#")[0].strip() for block in blocks(path, "sh") for line in block.splitlines()]
    return [shlex.split(line) for line in lines if line]


@pytest.mark.parametrize("path", [p for p in FILES if blocks(p, "sh")], ids=lambda p: p.name)
def test_commands_run_or_exist(path, tmp_path, monkeypatch):
    from koopfast.cli import main

    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), flags=re.M))
    monkeypatch.chdir(tmp_path)
    for argv in _commands(path):
        if argv[0] == "koopfast":
            assert main(argv[1:]) == 0, argv
        elif argv[0] == "make":
            assert set(argv[1:2]) <= targets, argv
        elif argv[0] == "cargo":
            if "--bench" in argv:
                assert (ROOT / "benches" / f"{argv[argv.index('--bench') + 1]}.rs").exists(), argv
        elif argv[0] in ("pip", "bash"):
            assert argv[0] == "pip" or (ROOT / argv[1]).exists(), argv
        elif argv[0] == "cd":  # `cd benches && ../.venv/bin/python bench_x.py`
            assert (ROOT / argv[1] / next(a for a in argv if a.endswith(".py"))).exists(), argv
        elif argv[0].endswith("/python"):  # a script run by the project's Python
            assert (ROOT / argv[1]).exists(), argv
        else:  # one of the project's own scripts
            assert (ROOT / argv[0]).is_file(), argv
