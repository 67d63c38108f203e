"""The results table: one row per method and case (every method sampled at the same control
period; the STT's continuous-time rows labelled "ideal"), in Markdown, CSV and JSON."""

from __future__ import annotations

from paper.runs import table_runs
from paper.settings import Context
from stt_sym.study.report import PAPER_COLUMNS, write_table


def rows(ctx: Context) -> list:
    """The :class:`~stt_sym.study.report.Row` of every run of both cases."""
    return [row for case in ("nominal", "disturbed") for _m, _r, row in table_runs(ctx, case)]


def make(ctx: Context) -> None:
    table = rows(ctx)
    ctx.out.mkdir(parents=True, exist_ok=True)
    paths = write_table(table, ctx.out, "results", PAPER_COLUMNS)
    ctx.written.extend(str(p) for p in paths)
    ctx.cache["table"] = table
