"""The paper's evaluation protocol (:mod:`.protocol`, with the test-seed ledger), the expert
memory's evaluation (:mod:`.memory`) and checkpoint selection by validation rollouts
(:mod:`.selection`)."""
