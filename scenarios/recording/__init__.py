"""The MCAP recording of a run: writing it, reading it back (cut off or not), salvaging it.

Layout of a recording:

- one channel per stream of the pair (topic = the Zenoh key, e.g. ``teleop/<pair>/master/state``), each
  declared before the first message whether or not the run publishes on it
  (:func:`common.messages.pair_streams`), message encoding ``json``, with a ``jsonschema`` schema
  generated from the message's msgspec Struct (schema name = the Struct's name, e.g. ``MasterState``; the
  top level is ``"type": "object"`` and every nested object is inlined, as Foxglove requires);
- ``log_time`` and ``publish_time`` in Unix ns (:mod:`scenarios.recording.timeline`: offline, the run's
  start plus virtual time; the recorder process, its wall clock at receipt and the sender's wall clock),
  ``sequence`` = the message's ``seq`` modulo 2**32;
- metadata records ``scenario`` (``name``, and ``scenario_json``: the validated Scenario struct as JSON,
  which decodes back into :class:`common.config.Scenario`), ``run`` (``mode``, ``pair``, the convention of
  each timestamp) and ``versions`` (python, numpy, zenoh, msgspec, mcap, zstandard, foxglove-sdk, this
  package), all written, and flushed, before the first message;
- zstd-compressed chunks, each closed at most :data:`scenarios.recording.sink.FLUSH_INTERVAL_NS` (100 ms)
  after its first message, in log time and in wall time, so that a killed writer loses at most that much.

**Sequence numbers.** MCAP's ``sequence`` field is an unsigned 32-bit integer; a message's ``seq`` goes up
to 2**53 - 1 (the stations count from 0 per stream and epoch, which passes 2**32 after 49 days at 1 kHz). The
field holds ``seq mod 2**32``, as a wrapping 32-bit publisher counter would, and the exact value is always
in the message itself (its ``seq`` field), which is what the reader uses.

**Non-finite numbers.** JSON has no NaN or infinity, and a Foxglove schema allows one type per field: a
float that is not finite is left out of the message and named in its ``non_finite`` object
(:mod:`scenarios.recording.schemas`), and the reader puts it back.

A recording that was cut off (a killed recorder) is read through its last complete chunk
(:mod:`scenarios.recording.reader`), and :func:`scenarios.recording.salvage.salvage` rewrites it as a
valid file.
"""
