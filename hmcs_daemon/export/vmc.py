"""Live VMC protocol output (OSC over UDP) for avatar apps: VSeeFace, VNyan, Warudo, Unity (EVMC4U).

What a VMC receiver expects: humanoid bones by Unity's ``HumanBodyBones`` names, each bone's rotation
*local* (relative to its parent bone), *relative to the avatar's T-pose* (a normalised humanoid: every
bone's rotation is the identity in the T-pose), in Unity's *left-handed, Y-up* frame. Our segments are
orientations in ENU relative to their own segment frames. The export takes three documented steps
(:class:`VmcMapping`):

1. **Rest pose, N-pose to T-pose.** A segment's T-pose orientation is ``q_T = Skeleton.calibration_pose
   (segment, "tpose")`` (the N-pose frame turned by the segment's ``tpose_rotation_deg``: arms raised
   sideways). Its world rotation away from the T-pose is ``W = q_GB q_T^-1`` (ENU): the rotation a
   normalised avatar's bone has in the world.
2. **Global to local.** ``L = W_parent^-1 W`` with ``W_parent`` the nearest ancestor segment that has a
   bone (the root segment: ``L = W``). Unity bones between the two that we do not drive (``Chest``,
   ``Neck`` under a driven ``Spine`` and ``Head``) are sent as the identity, so ``L`` is also local to
   the bone's Unity parent.
3. **Handedness, ENU to Unity.** Unity's axes are X = the subject's right, Y = Up, Z = forward
   (left-handed); ``M`` maps ENU coordinates to them (:func:`hmcs_daemon.export.frames.unity_matrix`,
   determinant -1) and a rotation ``R`` becomes ``M R M^T`` (:func:`hmcs_daemon.export.frames.to_unity`:
   ``[w, x, y, z] -> [w, -M (x, y, z)]``). The conversion keeps products (``M R1 R2 M^T =
   M R1 M^T M R2 M^T``), so it may come before or after step 2.

Back again (what the tests check): compose the local rotations down the chain, ``U = L_root ... L``,
then ``q_GB = from_unity(U) q_T``.

Each frame is one OSC bundle: ``/VMC/Ext/Root/Pos`` ("root": the avatar's root on the ground below the
body's ``root_position``, the identity rotation: we measure no translation or heading of the whole body
apart from the segments'), one ``/VMC/Ext/Bone/Pos`` per bone (name, local position x y z in metres from
the T-pose, ``Hips`` from the root; rotation x y z w), then ``/VMC/Ext/OK`` (loaded 1, calibration state
3 = calibrated, mode 0, tracking 1) and ``/VMC/Ext/T`` (the frame's device time, s). Frames go out at
most ``rate_hz`` (default 60) per second of device time, from the output's own thread: VMC is a live
output (the outputs policy of :mod:`hmcs_daemon.sinks.base`), so frames that find it behind are shed and
counted, never waited for.
"""

from __future__ import annotations

import logging
import math
import socket
from typing import Mapping

import numpy as np

from hmcs_daemon.body.skeleton import Skeleton
from hmcs_daemon.export.frames import to_unity, unity_matrix
from hmcs_daemon.export.opensense import base_name
from hmcs_daemon.export.settings import DEFAULT_RATE_HZ
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.sinks.base import NodeOutput, Sink

log = logging.getLogger(__name__)

INSTALL_HINT = "python-osc is not installed; install the VMC extra: python3 -m pip install 'hmcs[vmc]'"

#: our segment base names -> HumanBodyBones; sided ones get "Left" / "Right" from the segment's side
BONES = {"pelvis": "Hips", "chest": "Spine", "trunk": "Spine", "torso": "Spine", "head": "Head",
         "shoulder": "Shoulder", "upper_arm": "UpperArm", "forearm": "LowerArm", "hand": "Hand",
         "thigh": "UpperLeg", "shank": "LowerLeg", "foot": "Foot"}
_CENTRAL = {"Hips", "Spine", "Chest", "Neck", "Head"}
#: Unity's humanoid parent of each bone we use
UNITY_PARENT = {"Hips": None, "Spine": "Hips", "Chest": "Spine", "Neck": "Chest", "Head": "Neck"}
for _side in ("Left", "Right"):
    UNITY_PARENT.update({f"{_side}Shoulder": "Chest", f"{_side}UpperArm": f"{_side}Shoulder",
                         f"{_side}LowerArm": f"{_side}UpperArm", f"{_side}Hand": f"{_side}LowerArm",
                         f"{_side}UpperLeg": "Hips", f"{_side}LowerLeg": f"{_side}UpperLeg",
                         f"{_side}Foot": f"{_side}LowerLeg"})


def bone_name(segment) -> str | None:
    """The HumanBodyBones name of a segment (:class:`hmcs_daemon.body.skeleton.Segment`), or ``None``."""
    b = BONES.get(base_name(segment.name))
    if b is None:
        return None
    if b not in _CENTRAL:
        if segment.side not in ("right", "left"):
            return None
        b = ("Right" if segment.side == "right" else "Left") + b
    return b


def require_python_osc() -> None:
    """:raises hmcs_daemon.errors.UsageError: python-osc is missing (the message says how to install it)."""
    from hmcs_daemon.errors import UsageError

    try:
        import pythonosc  # noqa: F401
    except ImportError:
        raise UsageError(INSTALL_HINT) from None


class VmcMapping:
    """Our body's segments as VMC bones (module docstring, steps 1-3).

    :param skeleton: the body. :param forward: the world axis it faces.
    """

    def __init__(self, skeleton: Skeleton, forward: str | float = "+x") -> None:
        self.skeleton = skeleton
        self.forward = forward
        self.M = unity_matrix(forward)
        self.bones: dict[str, str] = {}
        for s in skeleton.segments:
            b = bone_name(s)
            if b is None:
                log.info("VMC: segment %s has no humanoid bone; not sent", s.name)
            elif b in self.bones.values():
                log.info("VMC: segment %s would be a second %s; not sent", s.name, b)
            else:
                self.bones[s.name] = b
        if not self.bones:
            raise ValueError(f"body {skeleton.name!r}: none of its segments maps to a humanoid bone "
                             f"(segment names: {', '.join(sorted(BONES))}, with _r / _l and a side)")
        #: segment -> nearest ancestor segment with a bone (None: the bone is local to the avatar)
        self.parent: dict[str, str | None] = {}
        for seg in self.bones:
            p = skeleton.segment(seg).parent
            while p and p not in self.bones:
                p = skeleton.segment(p).parent
            self.parent[seg] = p or None
        # Unity bones between a bone and its driven ancestor: held at the T-pose (identity)
        self.fillers: list[str] = []
        for seg, b in self.bones.items():
            anc = self.bones.get(self.parent[seg]) if self.parent[seg] else None
            chain, u = [], UNITY_PARENT.get(b)
            while u is not None and u != anc:
                chain.append(u)
                u = UNITY_PARENT.get(u)
            if anc is not None and u == anc:
                self.fillers += [c for c in chain if c not in self.fillers and c not in self.bones.values()]
        self.q_t = {s.name: skeleton.calibration_pose(s.name, "tpose", forward) for s in skeleton.segments}
        # for local_rotations: the bones' segments in order, their T-poses inverted, their parents' rows
        self._segs = list(self.bones)
        self._bone_names = [self.bones[seg] for seg in self._segs]
        self._q_t_inv = Q.conjugate(np.stack([self.q_t[seg] for seg in self._segs]))
        self._parent_rows = np.array([self._segs.index(self.parent[seg]) + 1 if self.parent[seg] else 0
                                      for seg in self._segs])
        # T-pose joint positions (ENU), for the bones' local positions (Unity axes)
        joints = skeleton.joint_positions(self.q_t, forward)
        #: the avatar's root: on the ground below the body's root joint (Unity axes, m)
        ground = np.array([skeleton.root_position[0], skeleton.root_position[1], 0.0])
        self.root_position = self.M @ ground
        self.positions: dict[str, np.ndarray] = {}
        for seg in self.bones:
            p = self.parent[seg]
            rel = joints[seg] - joints[p] if p else (joints[seg] - ground) * (self.bones[seg] == "Hips")
            self.positions[seg] = self.M @ rel

    def local_rotations(self, q_segments: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Bone name -> local Unity rotation ``[w, x, y, z]`` (4,) from ``q_GB`` of the node-driven segments
        (the others follow their parent), fillers included as the identity."""
        qs = self.skeleton.resolve(q_segments, self.forward)
        # all bones at once: world rotation from the T-pose, then local to the parent bone (row 0: the world)
        world = np.empty((len(self._segs) + 1, 4))
        world[0] = (1.0, 0.0, 0.0, 0.0)
        world[1:] = Q.multiply(np.stack([qs[seg] for seg in self._segs]), self._q_t_inv)
        local = Q.multiply(Q.conjugate(world[self._parent_rows]), world[1:])
        unity = Q.canonical(to_unity(Q.normalize(local), self.M))
        out = dict(zip(self._bone_names, unity))
        for f in self.fillers:
            out[f] = np.array([1.0, 0.0, 0.0, 0.0])
        return out

    def bundle(self, t: float, q_segments: Mapping[str, np.ndarray]) -> bytes:
        """One frame as an OSC bundle (datagram bytes); needs python-osc."""
        from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
        from pythonosc.osc_message_builder import OscMessageBuilder

        def msg(address: str, *args) -> object:
            m = OscMessageBuilder(address=address)
            for a in args:
                m.add_arg(a, "s" if isinstance(a, str) else "i" if isinstance(a, int) else "f")
            return m.build()

        b = OscBundleBuilder(IMMEDIATELY)
        b.add_content(msg("/VMC/Ext/Root/Pos", "root", *(float(v) for v in self.root_position), 0.0, 0.0, 0.0, 1.0))
        seg_of = {v: k for k, v in self.bones.items()}
        for bone, q in self.local_rotations(q_segments).items():
            pos = self.positions[seg_of[bone]] if bone in seg_of else np.zeros(3)
            w, x, y, z = (float(v) for v in q)
            b.add_content(msg("/VMC/Ext/Bone/Pos", bone, *(float(v) for v in pos), x, y, z, w))
        b.add_content(msg("/VMC/Ext/OK", 1, 3, 0, 1))
        b.add_content(msg("/VMC/Ext/T", float(t)))
        return b.build().dgram


class VmcSink(Sink):
    """Sends body frames (``handle_body``) to a VMC receiver at ``host:port`` (module docstring).

    It is the target of a live body-frame output (:class:`hmcs_daemon.export.sink.BodyFramesOutput`):
    that output's own thread calls it and sheds frames when it falls behind, so acquisition never waits.

    :param skeleton: the body. :param forward: its forward axis.
    :param required: segments every frame must hold (the node-driven ones); frames before all of them
        are aligned are not sent.
    :param rate_hz: most frames per second of device time.
    """

    lossless = False

    def __init__(self, host: str, port: int, skeleton: Skeleton, forward: str | float = "+x", *,
                 required=(), rate_hz: float = DEFAULT_RATE_HZ) -> None:
        require_python_osc()
        if not (0 < port < 65536):
            raise ValueError(f"VMC port must be 1..65535, got {port!r}")
        if not rate_hz > 0:
            raise ValueError(f"VMC rate_hz must be > 0, got {rate_hz!r}")
        self.mapping = VmcMapping(skeleton, forward)
        self.address = (host, int(port))
        self.period = 1.0 / float(rate_hz)
        self.required = frozenset(required)
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as err:
            raise ValueError(f"VMC host {host!r}: {err.strerror}") from None
        self._sock: socket.socket | None = socket.socket(info[0], socket.SOCK_DGRAM)
        self._target = info[4]
        self._last = self._next = -math.inf
        self.sent = 0
        self.errors = 0

    def handle(self, out: NodeOutput) -> None:
        pass

    def handle_body(self, t_dev: float, q_segments: dict[str, np.ndarray]) -> None:
        if self._sock is None or not self.required <= q_segments.keys():
            return
        if t_dev < self._last:
            self._next = -math.inf  # the pace node started over
        self._last = t_dev
        if t_dev < self._next - 1e-9:
            return
        # due times advance by whole periods, so 100 Hz frames give 60 frames a second, not 50
        self._next = self._next + self.period if t_dev - self._next < self.period else t_dev + self.period
        try:
            self._sock.sendto(self.mapping.bundle(t_dev, q_segments), self._target)
            self.sent += 1
        except OSError as err:  # a receiver that is not there yet is not a failure of a live output
            if self.errors == 0:
                log.warning("VMC: cannot send to %s:%d (%s); going on", *self.address, err)
            self.errors += 1

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            log.info("VMC: %d frames sent to %s:%d, %d send errors", self.sent, *self.address, self.errors)
