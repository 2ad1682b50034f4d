"""Wire formats: streaming decoders from bytes to :class:`drivers.sample.Sample` (no threads, no I/O)."""
