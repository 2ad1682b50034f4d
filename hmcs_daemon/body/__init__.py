"""The body: sensor-to-segment alignment, the skeleton (forward kinematics) and joint angles."""

from hmcs_daemon.body.alignment import Alignment, NodeAlignment, calibrate_pose, load_alignment, save_alignment
from hmcs_daemon.body.joints import body_angles, elbow_angles, shoulder_angles
from hmcs_daemon.body.skeleton import Skeleton, load_body, load_skeleton, npose_quaternion

__all__ = ["Alignment", "NodeAlignment", "calibrate_pose", "load_alignment", "save_alignment", "body_angles",
           "elbow_angles", "shoulder_angles", "Skeleton", "load_body", "load_skeleton", "npose_quaternion"]
