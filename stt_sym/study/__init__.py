"""Studies: the method registry (:mod:`~stt_sym.study.methods`), the study engine
(:mod:`~stt_sym.study.engine`), the row schema and writers (:mod:`~stt_sym.study.report`) and the
figures (:mod:`~stt_sym.study.plotting`)."""
