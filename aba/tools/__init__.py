"""Operator tools: processes that watch, record and replay a running system.

* :mod:`aba.tools.monitor` — ``aba monitor``: a live dashboard of the service graph (liveliness
  tokens + status queryables), per-key message rates and the episode in progress; ``--foxglove``
  serves the decoded channels live (:mod:`aba.tools.foxglove_live`, a Foxglove WebSocket server).
* :mod:`aba.tools.recorder` — ``aba record``: every message under a namespace into an MCAP file
  (:mod:`aba.tools.recording_writer`: a raw channel per key with the exact msgpack bytes, plus
  decoded channels in Foxglove's well-known schemas, :mod:`aba.tools.foxglove_schemas`);
  :mod:`aba.tools.episode_recording` records one rollout's namespace while it runs.
* :mod:`aba.tools.replay` — ``aba replay``: republish a recording's raw channels with their
  original timing; ``--inspect`` lists its channels.
* :mod:`aba.tools.recording` — the recording format (channel naming, metadata);
  :mod:`aba.tools.recording_reader`, the reader that validates a file and names what is wrong.

They import ``aba_proto``, ``aba_runtime`` and ``aba_domain``, never a service, and only subscribe
and query status — except ``replay``, whose job is to publish.
"""
