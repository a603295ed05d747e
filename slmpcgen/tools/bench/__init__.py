"""``slmpcgen bench``: the time of one control step of the generated C, stage by stage, on the
QPs of a realistic closed loop, next to the numpy + osqp reference measured in the same run.
:mod:`~slmpcgen.tools.bench.recording` records the reference closed loop and times the
reference on it; :mod:`~slmpcgen.tools.bench.harness` compiles the generated C with a harness
and replays the recording through it (no Python in the timed loop);
:mod:`~slmpcgen.tools.bench.statistics` keeps each step's minimum over the replays and reduces
those to percentiles and a verdict; :mod:`~slmpcgen.tools.bench.format` prints the table;
:mod:`~slmpcgen.tools.bench.run` does all of it in order (:func:`run_bench`); and
:mod:`~slmpcgen.tools.bench.errors` holds :class:`BenchError`. This package re-exports the
names other code uses."""

from slmpcgen.tools.bench.errors import BenchError
from slmpcgen.tools.bench.format import format_table
from slmpcgen.tools.bench.harness import harness_source
from slmpcgen.tools.bench.recording import closed_loop_qps, record, truncate, write_recording
from slmpcgen.tools.bench.run import run_bench
from slmpcgen.tools.bench.statistics import (
    INPUT_TOLERANCE,
    TWIN_TOLERANCE,
    BenchResult,
    failures,
    input_tolerance,
)

__all__ = [
    "INPUT_TOLERANCE",
    "TWIN_TOLERANCE",
    "BenchError",
    "BenchResult",
    "closed_loop_qps",
    "failures",
    "format_table",
    "harness_source",
    "input_tolerance",
    "record",
    "run_bench",
    "truncate",
    "write_recording",
]
