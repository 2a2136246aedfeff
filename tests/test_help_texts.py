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
