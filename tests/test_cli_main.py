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


def test_a_subcommand_run_imports_only_its_own_module():
    """``hmcs fuse ...`` builds the fuse parser alone: the other commands' modules (the simulator's
    scenarios among them) are not imported, so the command starts faster; ``--version`` still works."""
    import subprocess
    import sys

    code = ("import sys\nfrom hmcs_daemon.cli.main import main\n"
            "try:\n    main(['fuse', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.startswith(('hmcs_daemon.cli.', 'hmcs_daemon.simulator'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "['hmcs_daemon.cli.fuse', 'hmcs_daemon.cli.main']"
    version = subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main", "--version"], capture_output=True,
                             text=True, check=True).stdout
    assert version.startswith("hmcs ") and len(version.split()) == 2
