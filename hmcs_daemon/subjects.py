"""The bodies (subjects) of a configuration at run time: one :class:`~hmcs_daemon.pipeline.BodyTracker`
per body, each fed every node output and keeping only its own nodes'.

A config has no body, one (``[body]``, or a single ``[[bodies]]`` table) or several (``[[bodies]]``).
Naming follows ``Config.subject_of``: a ``[[bodies]]`` body's name is its subject and appears in entity
paths and LSL names; the ``[body]`` table has no subject name and keeps the one-body names.
"""

from __future__ import annotations


def body_trackers(cfg, sinks=(), **options) -> list:
    """A :class:`~hmcs_daemon.pipeline.BodyTracker` for every body of ``cfg`` (a
    :class:`hmcs_daemon.config.Config`), in config order, each sending its skeleton to ``sinks``.

    Each tracker takes its body's model, ``forward`` axis, nodes and subject name; its pace node is the
    body's first node. ``options`` go to every tracker (``period_s``, ``history_s``, ``time_base``).
    """
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.pipeline import BodyTracker

    out = []
    for body in cfg.bodies:
        out.append(BodyTracker(load_body(body.model), list(sinks), forward=body.forward,
                               pace_node=body.nodes[0] if body.nodes else None, nodes=body.nodes,
                               subject=body.name, **options))
    return out


def all_bones(trackers) -> list[tuple[str, str]] | None:
    """Every tracker's bones, once each (``None`` without trackers): the joint-name pairs a sink draws
    (a pair is drawn for a skeleton only when both its joints are in it)."""
    if not trackers:
        return None
    seen: dict[tuple[str, str], None] = {}
    for tr in trackers:
        for b in tr.bones():
            seen.setdefault(tuple(b), None)
    return list(seen)
