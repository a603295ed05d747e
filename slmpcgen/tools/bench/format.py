"""The printing of ``slmpcgen bench``: the table of a :class:`BenchResult` (what was measured
where, the per-stage times, the iterations, the statuses and the input check), ending with a
``FAILED`` line when the result fails."""

from __future__ import annotations

from slmpcgen.tools.bench.statistics import BenchResult, failures, input_tolerance


def sparse(result: BenchResult) -> bool:
    """The bench built the sparse formulation."""
    return result.formulation == "sparse"


def twin(result: BenchResult) -> bool:
    """The reference's solver is the C's numpy twin (the interior-point method)."""
    return result.reference_solver == "ipm"


def reference_class(result: BenchResult) -> str:
    """The reference controller the bench timed."""
    if sparse(result):
        return "SparseReferenceController"
    return {"ltv": "LtvReferenceController", "sqp": "SqpReferenceController"}.get(
        result.mode, "ReferenceController")


def format_table(result: BenchResult) -> str:
    """The table ``slmpcgen bench`` prints; it ends with a ``FAILED`` line when
    :func:`failures` has reasons."""
    m = result.machine
    ram = result.workspace_bytes + result.solver_bytes
    duration = (result.steps - 1) * result.sample_time
    over = f"> {result.sample_time * 1e3:g} ms"
    labels = {"linearize": "C linearize", "discretize": "C discretize",
              "condense": "C condense", "solve": "C solve", "sum of stages": "C sum of stages",
              "step": "C step", "feedback": "C feedback", "step, one replay": "C step, 1 replay",
              "reference step": "reference step"}

    def statuses(counts: tuple[tuple[str, int], ...]) -> str:
        return ", ".join(f"{s} {n}" for s, n in counts)

    lines = [
        f"bench: {result.model}, {result.steps} steps ({duration:g} s) of "
        f"{result.reference_file}, {result.repeat} replay{'s' if result.repeat != 1 else ''}"
        f" of each, per-step minimum",
        f"controller: backend {result.backend}, {result.precision}, mode {result.mode}"
        + ("  (ltv: C condense includes the N interval linearizations and discretizations; "
           "C linearize/discretize are the single-point stages, not part of the step)"
           if result.mode == "ltv" else
           "  (sqp: C step runs up to the SQP iterations, each an LTV condense and solve; the "
           "stage rows are those of one iteration)" if result.mode == "sqp" else ""),
        (f"QP (stage-wise, stacked): {result.n_var} variables, {result.n_con} rows (the "
         f"dynamics' equality rows included)" if sparse(result) else
         f"QP: {result.n_var} variables, {result.n_con} constraint rows") +
        f"; static RAM: workspace "
        f"{result.workspace_bytes} B + solver data {result.solver_bytes} B = {ram} B "
        f"({ram / 1024:.1f} KiB)",
        f"machine: {m.cpu}, {m.logical_cpus} logical CPUs ({m.usable_cpus} usable), {m.system}, "
        f"{m.date}",
        f"C: {m.compiler}; {m.compiler_command} {m.flags} (OSQP files: + their silencers); "
        f"clock_gettime(CLOCK_MONOTONIC), resolution {result.replay.clock_resolution_ns} ns",
        f"reference: {m.python}; time.perf_counter around {reference_class(result)}.step",
        "C stages: one replay timing each stage; C step: a separate replay timing the whole "
        "step, prepare then feedback; C feedback: its feedback alone, the latency from the "
        "measurement to the input (" + ("the whole step in mode slmpc" if result.mode ==
                                        "slmpc" else "see the header for what each holds")
        + f"); every line is the per-step minimum over the {result.repeat} replays, but "
        "'C step, 1 replay': the first step replay's raw times (what one run sees)",
        "",
        f"{'time per step [us]':<22}{'median':>10}{'p90':>10}{'p99':>10}{'max':>10}"
        f"{'max at':>8}{over:>9}",
    ]
    for row in result.rows:
        s = row.seconds
        lines.append(f"{labels[row.label]:<22}{s.median * 1e6:>10.1f}{s.p90 * 1e6:>10.1f}"
                     f"{s.p99 * 1e6:>10.1f}{s.max * 1e6:>10.1f}{row.worst_step:>8d}"
                     f"{row.over_sample_time:>9d}")
    lines += [
        f"{'reference / C step':<22}{result.ratio:>9.1f}x  (medians); max at: the step of the "
        f"maximum; {over.strip()}: steps longer than the sample time",
        "",
        f"{'solver iterations':<22}{'median':>10}{'p99':>10}{'max':>10}",
    ]
    for label, its in ((f"C ({result.backend})", result.c_iterations),
                       (f"reference ({result.reference_solver})",
                        result.reference_iterations)):
        lines.append(f"{label:<22}{its.median:>10g}{its.p99:>10.1f}{its.max:>10g}")
    lines += [
        "",
        f"C status: {statuses(result.c_statuses)}; reference status: "
        f"{statuses(result.reference_statuses)}",
        f"C inputs vs reference inputs: max |u_C - u_ref| / max(1, |u_ref|) = "
        f"{result.max_input_deviation:.2g} (tolerance {input_tolerance(result):g}: "
        f"{'pass' if result.max_input_deviation <= input_tolerance(result) else 'FAIL'})",
        ("  (the C's numpy twin: the same method, which on flat QPs the stopping bound leaves "
         "free to ~1e-4; beyond it is a fault)" if result.precision == "double" else
         "  (the C in float against its numpy twin in double: float's stopping bound, 1e-5 of "
         "the scale, leaves up to ~0.2 on flat QPs; slmpcgen validate checks the double build)")
        if twin(result) else
        "  (a gross check: the reference is OSQP stopped at eps 1e-5, so values up to ~0.3 "
        "are its own error; slmpcgen validate checks the C solver to 1e-6)",
    ]
    reasons = failures(result)
    if reasons:
        lines.append(f"FAILED: {'; '.join(reasons)}; exit status 1")
    return "\n".join(lines)
