"""The functional-correspondence matcher (pure logic; the Zenoh adapter is ``service.py``).

- :mod:`services.matcher.proprio`, :mod:`.alignment`, :mod:`.modes`, :mod:`.baselines`: the steps
  of a match (proprio filter, functional alignment, behaviour modes, the baselines' cosine score);
  :mod:`services.matcher.matching`: the transport-free ``Matcher`` that runs them.
- :mod:`services.matcher.segmentation` (with :mod:`.colour_model`): ``Segmenter`` backends ``sim``
  and ``cv`` → ``SegmentMap``.
- :mod:`services.matcher.index`: the ID side's masks, segmented once and stored as packed bits.
- :mod:`services.matcher.features`, :mod:`.feature_bank`: frozen image features for DINOEmbed.
- :mod:`services.matcher.id_side`: what a worker loads per task.

The expert's language is :mod:`aba_proto.language` (shared with the expert gateway).
"""
