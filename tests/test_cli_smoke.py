"""The `cdpr` entry point: help works, unknown commands are one-line errors."""
from __future__ import annotations

import pytest

from tools.cli import main


def test_help_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "cdpr" in capsys.readouterr().out


def test_unknown_command_is_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice" in err[0]


@pytest.mark.parametrize("command", ["demo", "run", "sim", "replay", "ik", "fk", "workspace"])
def test_sub_command_help_has_no_doubled_percent(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """argparse formats help strings with %: a literal '%%' in the output is a formatting mistake."""
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "%%" not in out and "usage: cdpr" in out


def test_run_help_description_is_whole_sentences(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split("options:")[0].split())
    assert "1–2 for refusals and bad arguments." in text
