"""Export: C99 code of the controller, tube and model (:mod:`~stt_sym.export.codegen`) and the
derivative checks of the exported expressions (:mod:`~stt_sym.export.derivatives`)."""
