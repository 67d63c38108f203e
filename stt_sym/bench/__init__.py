"""Benchmarks that print ratios (``python -m stt_sym.bench.<name>``); never imported by the library."""
