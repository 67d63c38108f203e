"""The STT control laws and the controller object (:mod:`~stt_sym.control.law`)."""
