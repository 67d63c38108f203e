"""Synthesis: the route search that certifies candidates (:mod:`~stt_sym.synthesis.routes`), the
rate-aware law design (:mod:`~stt_sym.synthesis.law_design`) and the one-call pipeline
(:mod:`~stt_sym.synthesis.pipeline`)."""
