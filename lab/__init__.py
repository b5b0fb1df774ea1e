"""The lab: what measures the product — the evaluation protocol and its seed ledger (:mod:`.eval`),
the generated reports (:mod:`.report`), the benchmarks (:mod:`.bench`), the reliability runs
(:mod:`.chaos`) and the release check (:mod:`.release`). The product never imports it; the
``aba`` command offers it as the ``lab`` and ``bench`` groups (:mod:`.cli`)."""
