"""The README's and the docs' code blocks run as written.

Every ```python block runs, each file's blocks in order in one namespace, in a scratch folder.
Every ```sh line that is a `koopfast` command runs through the command-line entry point in that
folder. The other commands take minutes (set-up, benches, examples, the studies' sweeps run as
`.venv/bin/koopfast`) and run in CI or by hand, so here each is checked as far as it can be without
running it: a make target exists, a script or cargo bench exists, a `pip install` names extras
pyproject.toml defines, and a `.venv/bin/koopfast` line parses with the command's own parser and
names files that exist (a sweep's spec is read and checked). Every ```c block is a C program: after
its file's Python blocks have run (they export the controller it includes), it is compiled with
the strict flags `compile_c` uses, with every other C source in the folder, and must run and exit
0. Blocks in any other language fail the test, so no code block goes unchecked.
"""

import re
import shlex
import subprocess
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs" / "studies").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.S | re.M)


# Docs whose examples start a local Ray.
RAY_DOCS = {"sweeps.md"}


def with_blocks(language: str) -> list:
    """The files with `language` blocks, those that start Ray marked `ray`."""
    return [pytest.param(p, marks=pytest.mark.ray) if p.name in RAY_DOCS else p for p in FILES if blocks(p, language)]


def blocks(path: Path, language: str) -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang == language]


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_code_blocks_are_python_or_commands(path):
    languages = {lang for lang, _ in FENCE.findall(path.read_text())}
    assert languages <= {"python", "sh", "c"}, f"{path.name}: fences other than python, sh and c: {languages}"


@pytest.mark.parametrize("path", with_blocks("python"), ids=lambda p: p.name)
def test_python_blocks_run(path, tmp_path, monkeypatch, capsys):
    if path.name == "gym.md":
        pytest.importorskip("gymnasium")  # the optional `gym` extra
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks(path, "python"):
        exec(compile(block, str(path), "exec"), namespace)
    assert capsys.readouterr().out, f"{path.name}: its examples print what they show"
    _run_c_programs(path, tmp_path)


def _run_c_programs(path: Path, folder: Path) -> None:
    from koopfast.c_export import CFLAGS

    programs = blocks(path, "c")
    sources = [str(p) for p in folder.rglob("*.c")]  # what the Python blocks exported
    for i, program in enumerate(programs):
        main = folder / f"example_{i}.c"
        main.write_text(program)
        binary = folder / f"example_{i}"
        subprocess.run(["cc", *CFLAGS, str(main), *sources, "-o", str(binary), "-lm"], check=True, cwd=folder)
        done = subprocess.run([str(binary)], capture_output=True, text=True, cwd=folder)
        assert done.returncode == 0 and done.stdout, f"{path.name}: C example {i}: {done.stdout}{done.stderr}"


def _commands(path: Path) -> list[list[str]]:
    lines = [line.split("#")[0].strip() for block in blocks(path, "sh") for line in block.splitlines()]
    return [shlex.split(line) for line in lines if line]


@pytest.mark.parametrize("path", with_blocks("sh"), ids=lambda p: p.name)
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
        elif argv[0] == "pip":
            _check_pip(argv)
        elif argv[0] == "bash":
            assert (ROOT / argv[1]).exists(), argv
        elif argv[0] == ".venv/bin/koopfast":
            _check_long_command(argv)
        elif argv[0] == "cd":  # `cd benches && ../.venv/bin/python bench_x.py`
            assert (ROOT / argv[1] / next(a for a in argv if a.endswith(".py"))).exists(), argv
        elif argv[0].endswith("/python"):  # a script run by the project's Python
            assert (ROOT / argv[1]).exists(), argv
        else:  # one of the project's own scripts
            assert (ROOT / argv[0]).is_file(), argv


def _check_pip(argv: list[str]) -> None:
    """`pip install ".[extra,...]"`: this project, with extras its pyproject.toml defines."""
    assert argv[1] == "install" and len(argv) == 3, argv
    match = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", argv[2])
    assert match, f"{argv}: expected the project itself, '.' or '.[extras]'"
    extras = set((match.group(1) or "").split(",")) - {""}
    defined = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert extras <= set(defined), f"{argv}: extras {extras - set(defined)} are not in pyproject.toml"


def _check_long_command(argv: list[str]) -> None:
    """A command too long for the tests: it parses, its input files exist, a sweep's spec is valid."""
    from koopfast.cli import build_parser
    from koopfast.sweep import load_spec

    args = build_parser().parse_args(argv[1:])
    if argv[1] == "sweep":
        assert args.spec and args.out, argv
        load_spec(ROOT / args.spec)
    else:
        assert argv[1] == "reproduce", f"{argv}: no check for this command"


def _anchors(path: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings."""
    titles = [line.lstrip("#").strip().lower() for line in path.read_text().splitlines() if line.startswith("#")]
    return {re.sub(r"[^\w\- ]", "", t).replace(" ", "-") for t in titles}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_relative_links_reach_a_file_and_a_heading(path):
    for target, anchor in re.findall(r"\]\(([^)#\s]*)(#[^)\s]*)?\)", path.read_text()):
        if target.startswith("http"):
            continue
        linked = path.parent / target if target else path
        assert linked.exists(), f"{path.name}: link to {target} reaches no file"
        if anchor and linked.suffix == ".md":
            assert anchor[1:] in _anchors(linked), f"{path.name}: {target}{anchor} reaches no heading"


GUIDE_LINES = 200


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_no_page_names_an_issue_and_guides_stay_short(path):
    """The guides (docs/*.md) answer "how do I"; measured studies live in docs/studies/."""
    text = path.read_text()
    assert not re.search(r"\bissues? \d+|\bthe issue\b", text, flags=re.I), f"{path.name} names an issue"
    if path.parent.name == "docs":
        assert len(text.splitlines()) <= GUIDE_LINES, f"{path.name}: a guide of {len(text.splitlines())} lines"


def _public_callables():
    import inspect

    import koopfast
    import koopfast.gym
    import koopfast.learn

    for module in (koopfast, koopfast.learn, koopfast.gym):
        for name in module.__all__:
            obj = getattr(module, name)
            if not callable(obj) or (isinstance(obj, type) and issubclass(obj, BaseException)):
                continue
            try:
                parameters = [p for p in inspect.signature(obj).parameters if p != "self"]
            except (TypeError, ValueError):
                continue
            if parameters:
                yield f"{module.__name__}.{name}", obj


def test_every_public_callable_documents_its_parameters():
    """The API reference (`make docs`) is built from these docstrings."""
    import inspect

    undocumented = []
    for name, obj in _public_callables():
        doc = inspect.cleandoc(obj.__doc__ or "")
        if isinstance(obj, type) and obj.__init__.__doc__:
            doc += inspect.cleandoc(obj.__init__.__doc__)
        if "Parameters\n---" not in doc:
            undocumented.append(name)
    assert not undocumented, f"no numpydoc Parameters section: {undocumented}"
