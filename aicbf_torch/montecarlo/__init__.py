"""Batched Monte Carlo of seeded scenario families against the oracle (``aicbf montecarlo``)."""

from .report import markdown, summarise, write_reports
from .runner import BACKENDS, SINGLE_AGENT_T, Chunk, default_T, parse_seeds, read_results, run_chunk, run_montecarlo
from .stats import aggregate, wilson_interval

__all__ = ["BACKENDS", "SINGLE_AGENT_T", "Chunk", "aggregate", "default_T", "markdown", "parse_seeds", "read_results",
           "run_chunk", "run_montecarlo", "summarise", "wilson_interval", "write_reports"]
