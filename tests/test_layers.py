"""The layers declared in pyproject.toml hold: lint-imports (import-linter) finds no upward import and
no cycle, and the contracts would catch one (a planted upward import breaks them)."""

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from jaxquad.sweep.failure_folder import RERUN_COMMAND

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parent.parent


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("lint-imports")
    return subprocess.run(
        [str(exe), "--no-cache"], cwd=root, capture_output=True, text=True, env={"PYTHONPATH": str(root)}
    )


def test_the_import_contracts_are_kept():
    run = lint_imports(ROOT)
    assert run.returncode == 0, run.stdout[-3000:]
    assert "0 broken" in run.stdout


def test_an_upward_import_breaks_them(tmp_path):
    shutil.copytree(ROOT / "jaxquad", tmp_path / "jaxquad")
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    metrics = tmp_path / "jaxquad" / "metrics.py"
    metrics.write_text(metrics.read_text() + "\nfrom jaxquad.sweep import engine  # noqa\n")
    run = lint_imports(tmp_path)
    assert run.returncode == 1
    assert "jaxquad.metrics is not allowed to import jaxquad.sweep" in run.stdout


def _strings(tree):
    """Every string constant of a module but its docstrings (which may describe the command line)."""
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.FunctionDef | ast.ClassDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


def test_the_library_names_keywords_not_command_line_flags():
    # Messages name study keys and keyword arguments (any string, also one built before it is raised);
    # only jaxquad/cli.py knows its flags.
    import typer

    from jaxquad.cli import app

    group = typer.main.get_command(app)
    flags = {o for cmd in group.commands.values() for p in cmd.params for o in p.opts if o.startswith("--")}
    flags -= {"--help"}
    assert {"--samples", "--out", "--resume", "--lanes", "--scheduler", "--params"} <= flags
    pattern = re.compile("|".join(rf"(?<![\w-]){re.escape(f)}(?![\w-])" for f in sorted(flags)))
    found = [
        f"{path.relative_to(ROOT)}:{line}: {text!r}"
        for path in sorted((ROOT / "jaxquad").rglob("*.py"))
        if path.name != "cli.py"
        for line, text in _strings(ast.parse(path.read_text()))
        if pattern.search(text) and text != RERUN_COMMAND
    ]
    assert found == []


def test_the_one_command_the_library_prints_is_the_command_lines():
    """A failure run prints the command that reruns a design point (the one string outside jaxquad/cli.py
    that spells flags): its command and flags are the command line's."""
    import typer

    from jaxquad.cli import app

    words = RERUN_COMMAND.split()
    assert words[0] == "jaxquad"
    command = typer.main.get_command(app).commands[words[1]]
    flags = {o for p in command.params for o in p.opts}
    assert {w for w in words if w.startswith("--")} <= flags
