"""Memory while saving an ``.rrd``: the file output writes no chunk manifest unless asked (the SDK keeps
the manifest's entry of every chunk in memory until the file is closed), and a file without it is still
checked for completeness at close."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hmcs_daemon.sinks.rerun import RerunSink
from hmcs_daemon.sinks.rerun.rrd import has_footer, verify_rrd
from tests.conftest import REPO
from tests.rrd_reader import read_rrd
from tests.test_rerun_sink import _rows


@pytest.fixture
def file_sinks(monkeypatch):
    """Every ``rerun.FileSink`` made while the test runs, as ``(path, kwargs)`` (the real sink is made too)."""
    import rerun as rr

    made: list[tuple[str, dict]] = []
    real = rr.FileSink

    def spy(path, **kwargs):
        made.append((str(path), kwargs))
        return real(path, **kwargs)

    monkeypatch.setattr(rr, "FileSink", spy)
    return made


@pytest.mark.parametrize("manifest", [False, True])
def test_the_file_is_saved_with_a_manifest_only_when_asked(tmp_path, file_sinks, manifest):
    path = tmp_path / "m.rrd"
    rows = _rows(40)
    kwargs = {} if not manifest else {"file_manifest": True}
    sink = RerunSink(save=path, blueprint=False, file_period=0.01, **kwargs)
    for o in rows:
        sink.handle(o)
    sink.close()
    assert file_sinks == [(str(path), {"write_footer": manifest})]
    assert has_footer(path) is manifest
    assert not sink.failed and verify_rrd(path, footer=manifest) is None
    got = read_rrd(path).orientations()
    for node in {o.node for o in rows}:
        want = [o.q_sensor for o in rows if o.node == node]
        np.testing.assert_allclose(got[node][1], np.array(want, dtype=np.float32), atol=1e-6)


def test_a_file_without_footer_cut_short_fails_the_check(tmp_path):
    path = tmp_path / "nf.rrd"
    sink = RerunSink(save=path, blueprint=False, file_period=0.01)
    for o in _rows(60):
        sink.handle(o)
    sink.close()
    assert verify_rrd(path) is None
    assert "no footer" in verify_rrd(path, footer=True)  # asked for one, none there
    data = path.read_bytes()
    for cut in (len(data) - 7, len(data) // 2):  # the last message, or half the file, lost its end
        bad = tmp_path / f"cut{cut}.rrd"
        bad.write_bytes(data[:cut])
        why = verify_rrd(bad)
        assert why is not None and "cut short" in why, why


def test_the_memory_probe_runs(tmp_path):
    """``tools/rerun_mem_probe.py`` (the experiment behind the default): a few simulated seconds."""
    r = subprocess.run([sys.executable, str(REPO / "tools" / "rerun_mem_probe.py"), "--nodes", "2", "--minutes", "1",
                        "--pace", "0", "--period", "5", "--save", str(tmp_path / "p.rrd"), "--trim", "30"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "min  RSS" in ln]
    assert len(lines) == 1 and "chunks" in lines[0], r.stdout
    assert "after disconnect RSS" in r.stdout


def test_the_config_key_file_manifest():
    from hmcs_daemon import config

    base = '[[nodes]]\nname = "a"\ntransport = "sim://node?scenario=static"\n'
    assert config.loads(base, source="<t>").outputs.rerun.file_manifest is False
    on = config.loads(base + "[outputs.rerun]\nfile_manifest = true\n", source="<t>")
    assert on.outputs.rerun.file_manifest is True
    with pytest.raises(config.ConfigError) as err:
        config.loads(base + '[outputs.rerun]\nfile_manifest = "yes"\n', source="<t>")
    assert "outputs.rerun.file_manifest" in str(err.value)


def test_saving_prints_no_sdk_warning_about_the_missing_manifest(tmp_path):
    """The SDK warns once per file written without manifest; the daemon does so on purpose and quiets
    that one warning (unless RUST_LOG is set), and nothing else."""
    import os

    code = ("from hmcs_daemon.sinks.rerun import RerunSink\n"
            "from tests.test_rerun_sink import _rows\n"
            "s = RerunSink(save='q.rrd', blueprint=False, file_period=0.01)\n"
            "[s.handle(o) for o in _rows(20)]\n"
            "s.close()\n"
            "assert not s.failed\n")
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    env["PYTHONPATH"] = str(REPO)
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "write_footer" not in r.stderr and "manifest" not in r.stderr, r.stderr
    env["RUST_LOG"] = "warn"  # the user's own filter wins
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "write_footer=false" in r.stderr
