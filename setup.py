"""Build the optional compiled accelerators (the AHF step, the CSV columns of ``hmcs fuse``, the node
frame decoder's byte loop);
everything else is in pyproject.toml.

The extension is optional: without a C compiler the install still succeeds and the filter runs its
pure-Python reference implementation (``hmcs_daemon.fusion.accel.available()`` tells which).
"""

import sys

from setuptools import Extension, setup

try:  # the node-frame decoder makes numpy arrays; without numpy's headers it is not built (Python decodes)
    import numpy

    _NUMPY_INCLUDE = [numpy.get_include()]
except ImportError:
    _NUMPY_INCLUDE = None

# no fused multiply-add and no reassociation: the compiled step must round exactly like the Python
# reference; -O3 and -fno-math-errno keep every operation's rounding (sqrt becomes one instruction,
# errno is never read) and save about 8 % of the step's instructions
_ARGS = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-fast-math", "-fno-math-errno"]

setup(
    ext_modules=[
        Extension(
            "hmcs_daemon.fusion._ahf_accel",
            sources=["hmcs_daemon/fusion/_ahf_accel.c"],
            # with numpy's headers a per-sample call skips the buffer protocol (same values)
            include_dirs=_NUMPY_INCLUDE or [],
            define_macros=[("HMCS_NUMPY", "1")] if _NUMPY_INCLUDE else [],
            extra_compile_args=_ARGS,
            optional=True,
        ),
        # whole-table CSV reading and writing of `hmcs fuse` (hmcs_daemon/csv_columns.py is its twin)
        Extension(
            "hmcs_daemon._csv_accel",
            sources=["hmcs_daemon/_csv_accel.c"],
            extra_compile_args=_ARGS,
            optional=True,
        ),
        # the common case of the daemon's per-frame loop of a read pass (NodePipeline._process_frames is its twin)
        Extension(
            "hmcs_daemon._pass_accel",
            sources=["hmcs_daemon/_pass_accel.c"],
            depends=["drivers/formats/_slots.h"],
            # with numpy's headers a chunk's states array is made without a call of np.empty (same array)
            include_dirs=_NUMPY_INCLUDE or [],
            define_macros=[("HMCS_NUMPY", "1")] if _NUMPY_INCLUDE else [],
            extra_compile_args=_ARGS,
            optional=True,
        ),
    ] + ([] if _NUMPY_INCLUDE is None else [
        # the node frame decoder's byte loop (drivers/formats/node_frame.py is its twin)
        Extension(
            "drivers.formats._node_frame_accel",
            sources=["drivers/formats/_node_frame_accel.c"],
            depends=["drivers/formats/_slots.h"],
            include_dirs=_NUMPY_INCLUDE,
            extra_compile_args=_ARGS,
            optional=True,
        ),
    ])
)
