"""Wire formats: streaming decoders from bytes to :class:`drivers.sample.Sample` (no threads, no I/O).

==============  ===============================================================  =======================
name            format                                                           decoder
==============  ===============================================================  =======================
``hmcs``        the HMCS node frame (``docs/protocol.md``)                       ``NodeFrameDecoder``
``witmotion``   WitMotion 11-byte 0x55 protocol (WT901, BWT901CL, JY901)         ``WitMotionDecoder``
``i2cdevlib``   i2cdevlib ``a/g:`` raw text lines (optional ``mag:`` lines)       ``I2cdevlibDecoder``
``csv``         CSV text with a header line                                      ``CsvDecoder``
==============  ===============================================================  =======================

Decoders are imported lazily, so importing this package costs nothing.
"""

from __future__ import annotations

import importlib

from drivers.formats.base import DecoderStats, StreamDecoder

_DECODERS = {
    "hmcs": "drivers.formats.node_frame:NodeFrameDecoder",
    "witmotion": "drivers.formats.witmotion:WitMotionDecoder",
    "i2cdevlib": "drivers.formats.text_lines:I2cdevlibDecoder",
    "csv": "drivers.formats.text_lines:CsvDecoder",
}

FORMAT_NAMES = tuple(_DECODERS)


def decoder_class(name: str) -> type[StreamDecoder]:
    """The decoder class registered as ``name``."""
    try:
        target = _DECODERS[name]
    except KeyError:
        raise ValueError(f"unknown wire format {name!r}; known: {', '.join(_DECODERS)}") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def create_decoder(name: str, **options) -> StreamDecoder:
    """A new decoder for format ``name``; ``options`` go to its constructor (see each decoder)."""
    return decoder_class(name)(**options)


__all__ = ["DecoderStats", "StreamDecoder", "FORMAT_NAMES", "create_decoder", "decoder_class"]
