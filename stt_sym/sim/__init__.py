"""Closed-loop simulation: one run (:mod:`~stt_sym.sim.simulate`), held-input runs
(:mod:`~stt_sym.sim.held`), lock-step batches (:mod:`~stt_sym.sim.batch`), run metrics
(:mod:`~stt_sym.sim.metrics`)."""
