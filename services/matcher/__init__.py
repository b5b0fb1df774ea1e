"""The functional-correspondence matcher (pure logic; the Zenoh adapter is ``service.py``).

- :mod:`services.matcher.segmentation`: ``Segmenter`` backends ``sim`` and ``cv`` → ``SegmentMap``.
- :mod:`services.matcher.index`: the ID side's masks, segmented once and stored as packed bits.
- :mod:`services.matcher.matching`: proprio filter, functional alignment, behaviour modes,
  baselines, and the transport-free ``Matcher``.
- :mod:`services.matcher.bench`: latency and cv-segmentation benchmarks on the real datasets.

The expert's language is :mod:`aba_proto.language` (shared with the expert gateway).
"""
