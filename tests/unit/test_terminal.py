"""Terminal conventions of the CLIs: nothing wraps when output is piped, --help names python -m."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest
from rich.table import Table

from platform import cli
from tests.conftest import REPO_ROOT


def test_piped_output_never_wraps_ids_or_commands():
    out = io.StringIO()
    console = cli.console(file=out)
    command = "python -m platform.submit runs/experiments/" + "x" * 200 + "/spec.yaml --resume " + "y" * 60
    console.print(command)
    table = Table()
    table.add_column("checkpoint")
    table.add_row("runs/checkpoints/" + "z" * 150 + "/checkpoint.pt")
    console.print(table)
    lines = out.getvalue().splitlines()
    assert lines[0] == command  # one line, as printed
    assert any(("z" * 150) in line for line in lines)  # the table cell is not folded


@pytest.mark.parametrize("tool", ["submit", "status", "query", "index", "replay", "report", "race"])
def test_help_names_the_command_users_type(tool):
    done = subprocess.run([sys.executable, "-m", f"platform.{tool}", "--help"], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120, check=True)
    assert done.stdout.startswith(f"usage: python -m platform.{tool}")


def test_validation_errors_read_as_the_projects_own(tmp_path):
    from platform.spec import load_spec
    from sim.errors import BadInputError

    spec = tmp_path / "spec.yaml"
    spec.write_text("experiment: e\ntrack: no_such_track\njobs:\n  - {kind: evaluate, name: mc, controllers: [{name: b}]}\n")
    with pytest.raises(BadInputError) as caught:
        load_spec(spec)
    message = str(caught.value)
    assert "spec.yaml:2: track: unknown track 'no_such_track'" in message
    assert "Value error" not in message and "errors.pydantic.dev" not in message
