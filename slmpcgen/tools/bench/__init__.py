"""``slmpcgen bench``: :mod:`~slmpcgen.tools.bench.harness` is the former
``slmpcgen/tools/bench.py`` unchanged (moved first so its history follows), split along its jobs
in the next commit; this package re-exports the names other code uses."""

from slmpcgen.tools.bench.harness import (
    INPUT_TOLERANCE,
    BenchError,
    BenchResult,
    closed_loop_qps,
    failures,
    format_table,
    harness_source,
    record,
    run_bench,
    truncate,
    write_recording,
)

__all__ = [
    "INPUT_TOLERANCE",
    "BenchError",
    "BenchResult",
    "closed_loop_qps",
    "failures",
    "format_table",
    "harness_source",
    "record",
    "run_bench",
    "truncate",
    "write_recording",
]
