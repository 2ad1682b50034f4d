"""The ``hmcs`` entry point: every subcommand is registered, and bad input ends in one clear line."""

from __future__ import annotations

import pytest

from hmcs_daemon.cli.main import SUBCOMMANDS, build_parser, main


def test_every_subcommand_is_registered_with_help(capsys):
    parser = build_parser()
    for name in SUBCOMMANDS:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0
        assert f"hmcs {name}" in capsys.readouterr().out


def test_a_rejected_argument_is_one_error_line_not_a_traceback(tmp_path, capsys):
    assert main(["simulate", "arm_swing", "-o", str(tmp_path), "--duration", "8"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hmcs simulate: error:") and "duration" in err and "Traceback" not in err


def test_a_project_error_names_the_file(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    assert main(["fuse", str(missing), "-o", str(tmp_path / "out.csv")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("hmcs fuse: error:") and "nope.csv" in err
