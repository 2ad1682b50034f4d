"""Writing a body's frames as OpenSense or BVH files (``hmcs export`` and ``[outputs.export]``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from hmcs_daemon.export.bvh import BvhWriter
from hmcs_daemon.export.opensense import StoWriter, imu_columns, write_setup_files
from hmcs_daemon.export.settings import FORMATS
#: frames formatted per write by :meth:`BodyExport.write_frames`
CHUNK_FRAMES = 5000
#: the file each format writes, ``<body>`` + this
SUFFIXES = {"opensense": "_orientations.sto", "bvh": ".bvh"}


class BodyExport:
    """The open export files of one body: one writer per format, fed frame batches.

    :param folder: where the files go (created). :param body_name: their stem.
    :param skeleton: the body model. :param segment_nodes: segment -> node driving it.
    :param formats: any of :data:`FORMATS`. :param rate: the body's frame rate, Hz.
    :param forward: the body's forward axis. :param model: the ``.osim`` model the IMU placer reads: a
        file that exists from the working folder is named by its absolute path, anything else is taken
        relative to ``folder`` (``model.osim``: put the model beside the files).
    :param imu_names: node -> OpenSense column, overriding the template names.
    """

    def __init__(self, folder: str | os.PathLike, body_name: str, skeleton, segment_nodes: Mapping[str, str],
                 formats=FORMATS, rate: float = 100.0, forward: str | float = "+x",
                 model: str | os.PathLike = "model.osim", imu_names: Mapping[str, str] | None = None) -> None:
        unknown = [f for f in formats if f not in FORMATS]
        if unknown or not formats:
            raise ValueError(f"export formats must be among {', '.join(FORMATS)}, got {list(formats)!r}")
        if not segment_nodes:
            raise ValueError(f"body {body_name!r}: no node drives any of its segments, nothing to export")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.required = frozenset(segment_nodes)
        self.segment_nodes = dict(segment_nodes)
        # a model path that exists from here is written absolute; any other stays relative to the folder
        m = Path(model)
        self.model = str(m.resolve()) if not m.is_absolute() and m.is_file() else str(model)
        self.rate, self.forward = float(rate), forward
        self.paths: dict[str, Path] = {}
        self._sto: StoWriter | None = None
        self._bvh: BvhWriter | None = None
        self._t_first = self._t_last = None
        self._frames = 0
        if "opensense" in formats:
            cols = imu_columns(skeleton, segment_nodes, imu_names)
            self.paths["opensense"] = self.folder / f"{body_name}{SUFFIXES['opensense']}"
            self._sto = StoWriter(self.paths["opensense"], cols, rate, forward)
        if "bvh" in formats:
            self.paths["bvh"] = self.folder / f"{body_name}{SUFFIXES['bvh']}"
            self._bvh = BvhWriter(self.paths["bvh"], skeleton, rate, forward)

    @property
    def frames(self) -> int:
        """Frames written so far (BVH: with the held ones)."""
        if self._sto is not None:
            self._frames = self._sto.rows
        elif self._bvh is not None:
            self._frames = self._bvh.frames
        return self._frames

    def write(self, t: np.ndarray, segments: Mapping[str, np.ndarray]) -> None:
        """Frames at device times ``t`` (N,) s; ``segments``: segment -> (N, 4) ``q_GB`` for every required segment."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if len(t) == 0:
            return
        if self._t_first is None:
            self._t_first = float(t[0])
        self._t_last = float(t[-1])
        if self._sto is not None:
            self._sto.write(t, segments)
        if self._bvh is not None:
            self._bvh.write(t, segments)

    def write_frames(self, frames) -> None:
        """Every frame of a :class:`hmcs_daemon.export.body_frames.BodyFrames`, in chunks of
        :data:`CHUNK_FRAMES` (the text of an hour's frames is never held at once)."""
        for i in range(0, len(frames), CHUNK_FRAMES):
            self.write(frames.t[i:i + CHUNK_FRAMES], {k: frames.segments[k][i:i + CHUNK_FRAMES] for k in self.required})

    def close(self) -> dict[str, Path]:
        """Close the files and write the OpenSense setup files; returns every file written, by kind."""
        out = dict(self.paths)
        self._frames = self.frames  # keep the count once the writers are gone
        sto, bvh, self._sto, self._bvh = self._sto, self._bvh, None, None
        first_error: OSError | None = None
        for w in (sto, bvh):  # each file is closed (and the BVH frame count written) even if another fails
            if w is not None:
                try:
                    w.close()
                except OSError as err:
                    first_error = first_error or err
        if first_error is not None:
            raise first_error
        if sto is not None and self._t_first is not None:
            out.update(write_setup_files(self.paths["opensense"], self.model, (self._t_first, self._t_last),
                                         sto.columns, self.rate, self.forward))
        return out
