"""`apc COMMAND --help` speaks to the person running the command, not of the code's internals (issue 25:
`simulate` and `excite` spoke of "pydantic: the CLI's boundary", `LiveExperiment`, module files)."""

from __future__ import annotations

import pytest

from service import cli

INTERNALS = ("pydantic", "boundary", "LiveExperiment", "ExperimentDesign", "ControlCore", ".py", "plant_emulator.")


@pytest.mark.parametrize("command", ["simulate", "excite"])
def test_help_has_no_internals(command: str, capsys) -> None:
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = capsys.readouterr().out
    assert "usage: apc " + command in text
    assert [word for word in INTERNALS if word in text] == []


def test_the_viewer_command_printed_is_one_the_shell_finds(tmp_path, monkeypatch) -> None:
    """Issue 25: demo and identify printed `open: rerun FILE` while `rerun` was only in .venv/bin."""
    import sys
    from pathlib import Path

    from service.commands.viewer import rerun_command

    venv_bin = tmp_path / "venv" / "bin"
    venv_bin.mkdir(parents=True)
    (venv_bin / "rerun").write_text("#!/bin/sh\n")
    (venv_bin / "rerun").chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(venv_bin / "python"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert rerun_command() == str(Path("venv") / "bin" / "rerun")
    monkeypatch.setenv("PATH", str(venv_bin))
    assert rerun_command() == "rerun"
