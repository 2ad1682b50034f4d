"""Many hosts, one Rerun recording: two daemons log into one headless collector
(``rerun --bind 127.0.0.1 --port P --save FILE``) under their own ``/hosts/<host>/`` prefixes, and the
session's layout (``tools/rerun_hosts.py``) shows both."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from hmcs_daemon.sinks.rerun import free_port, port_open
from tests.conftest import REPO
from tests.waiting import wait_for

NODES = ("upper_arm", "forearm")


@pytest.mark.slow
def test_two_daemons_into_one_collector_recording(tmp_path):
    rerun_cli = shutil.which("rerun")
    if rerun_cli is None:
        pytest.skip("the rerun command (rerun-sdk) is not on PATH")
    from rerun.chunk import RrdReader

    port = free_port()
    merged = tmp_path / "merged.rrd"
    # its own process group: the `rerun` on PATH may be a wrapper that starts the viewer binary as a child
    collector = subprocess.Popen([rerun_cli, "--bind", "127.0.0.1", "--port", str(port), "--save", str(merged)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    procs = {}
    try:
        assert wait_for(lambda: port_open(port) or collector.poll() is not None, 30, poll=0.1)
        assert collector.poll() is None, collector.stderr.read().decode()
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(tmp_path))
        env.pop("DISPLAY", None)
        for host in ("lab1", "lab2"):
            (tmp_path / host).mkdir()
            procs[host] = subprocess.Popen(
                [sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--connect", url, "--recording-id", "session7",
                 "--host-name", host, "--no-status", "--duration", "6"],
                cwd=tmp_path / host, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # the session's layout, applied by the collector's user, shows every host
        r = subprocess.run([sys.executable, str(REPO / "tools" / "rerun_hosts.py"), "--hosts", "lab1,lab2", "--nodes",
                            ",".join(NODES), "--connect", url, "--recording-id", "session7"], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        for host, p in procs.items():
            _, err = p.communicate(timeout=90)
            assert p.returncode == 0, err
        time.sleep(1.0)  # the collector writes what it received
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        # it does not end on SIGINT within seconds; the file is readable without a footer
        os.killpg(collector.pid, signal.SIGKILL)
        collector.wait(10)
    reader = RrdReader(str(merged))
    recs = reader.recordings()
    assert [r.recording_id for r in recs] == ["session7"], [(r.application_id, r.recording_id) for r in recs]
    entities = {str(c.entity_path) for c in reader.stream(store=recs[0]).to_chunks()}
    for host in ("lab1", "lab2"):
        for node in NODES:
            assert f"/hosts/{host}/world/nodes/{node}" in entities, sorted(entities)[:40]
    assert not any(e.startswith("/world/nodes/") for e in entities)  # nobody kept the one-host paths
    origins = set()
    for bp in reader.blueprints():
        assert bp.application_id == "hmcs"
        for c in reader.stream(store=bp).to_chunks():
            rb = c.to_record_batch()
            if "ViewBlueprint:space_origin" in rb.schema.names:
                origins.update(v[0] for v in rb.column("ViewBlueprint:space_origin").to_pylist() if v)
    assert {"/hosts/lab1/world", "/hosts/lab2/world"} <= origins, origins


def test_hosts_blueprint_has_a_view_of_every_host():
    import rerun.blueprint as rrb

    from hmcs_daemon.sinks.rerun.hosts import hosts_blueprint

    bp = hosts_blueprint(["lab1", "lab2"], {"lab1": ["upper_arm"]}, subjects={"lab2": {"b_fore": "bob"}})

    def views(c):
        for x in getattr(c, "contents", []):
            yield from ([x] if isinstance(x, rrb.View) else views(x))

    vs = list(views(bp.root_container))
    assert [v.origin for v in vs if isinstance(v, rrb.Spatial3DView)] == ["/hosts/lab1/world", "/hosts/lab2/world"]
    names = [v.name for v in vs]
    assert "lab1: roll, pitch, yaw (deg)" in names and "lab2: node series" in names
    with pytest.raises(ValueError):
        hosts_blueprint([])
