"""Exports of the body's motion to the tools people analyse or animate it with.

- :mod:`.frames`: the fixed rotations between our ENU world and each tool's world (OpenSim's Y-up
  ground, BVH's Y-up world, Unity's left-handed Y-up world);
- :mod:`.body_frames`: one body frame per sample (every segment's orientation at one time), paired
  offline from recorded outputs, or live from :class:`hmcs_daemon.pipeline.BodyTracker`;
- :mod:`.opensense`: OpenSim OpenSense orientations ``.sto`` and the IMU placer / IMU inverse
  kinematics setup files;
- :mod:`.bvh`: the body as a BVH hierarchy and its motion;
- :mod:`.vmc`: live VMC protocol (OSC over UDP) to avatar apps;
- :mod:`.sink`: the ``.sto`` / ``.bvh`` written while ``hmcs run`` runs;
- :mod:`.settings`: the ``[outputs.export]`` and ``[outputs.vmc]`` tables.
"""
