"""The ``slmpcgen`` command line: a thin layer over the same functions a user can import.

Errors the user caused (a bad model file, a bad reference, a bad option) print one line,
``error: ...``, and exit with 2.
"""

from __future__ import annotations

import math
import signal
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar, cast

import click

from slmpcgen.backends.registry import BACKENDS, default_backend, kinds, serves
from slmpcgen.codegen.creal import PRECISIONS, Real
from slmpcgen.codegen.emit import Generated, generate
from slmpcgen.errors import SlmpcgenError, escaped, one_line
from slmpcgen.formulations.choice import choose, resolve, with_backend
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.registry import formulation as formulation_of
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.plant import MAX_SEED, initial_state, with_options
from slmpcgen.model.spec import (
    FORMULATION_KINDS,
    MAX_SQP_ITERATIONS,
    MODES,
    Backend,
    FormulationKind,
    Mode,
    ModelSpec,
    Precision,
    load_spec,
)
from slmpcgen.model.symbolic import SymbolicModel, build_symbolic, initial_state_warnings
from slmpcgen.native.crossbuild import cross_build, tool
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.conditioning import (
    DOUBLE_CONDITION_LIMIT,
    FLOAT_CONDITION_LIMIT,
    conditioning_warning,
    initial_condition_number,
)
from slmpcgen.tools.plant import make_plant
from slmpcgen.tools.simulate import (
    MAX_SAMPLES,
    Controller,
    SimulationResult,
    find_reference,
    initial_conditions,
    load_reference,
    runtime_values,
    simulate,
    status_class,
    write_trajectory,
)
from slmpcgen.tools.sweep import MAX_RUNS  # Dask is imported by a sweep only

T = TypeVar("T")
EXIT_USAGE = 2
#: A run that completed but failed its check (steps not solved, C inputs off the reference's).
EXIT_FAILED = 1
#: ``validate --points``: seeded points per class (each is a C call and a QP solve per stage).
MAX_POINTS = 10_000
#: ``bench --repeat``: replays of every step (each keeps a timing per step and stage).
MAX_REPEAT = 100


def _run(action: Callable[[], T]) -> T:
    try:
        return action()
    except SlmpcgenError as exc:
        click.echo(f"error: {exc}", err=True)  # str() of it is one escaped line
        sys.exit(EXIT_USAGE)


class _Seconds(click.ParamType):  # type: ignore[type-arg]  # generic from click 8.2
    """A duration: a finite number >= 0 in the model's time unit (``nan``, ``inf`` and ``-1``
    are refused here, the bound on the number of samples where the sample time is known)."""

    name = "time"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> float:
        if isinstance(value, float):
            return value
        try:
            seconds = float(value)
        except ValueError:
            self.fail(f"{value!r} is not a number", param, ctx)
        if not (math.isfinite(seconds) and seconds >= 0.0):
            self.fail(f"{value!r} is not a finite number >= 0", param, ctx)
        return seconds


class _OneLineUsageError(click.UsageError):
    """A usage error of click (a bad option value, a missing argument) printed as every input
    error is: one line, ``error: ...``, exit status 2."""

    def show(self, file: Any = None) -> None:
        hint = f" (see '{self.ctx.command_path} --help')" if self.ctx is not None else ""
        click.echo(f"error: {one_line(self.format_message().rstrip('.'))}{hint}", err=True)


class _Group(click.Group):
    """The command group whose usage errors, its own and its commands', are one line."""

    def make_context(self, info_name: str | None, args: list[str],
                     parent: click.Context | None = None, **extra: Any) -> click.Context:
        try:
            return super().make_context(info_name, args, parent, **extra)
        except _OneLineUsageError:
            raise
        except click.UsageError as exc:
            raise _OneLineUsageError(exc.format_message(), exc.ctx) from None

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except _OneLineUsageError:
            raise
        except click.UsageError as exc:
            raise _OneLineUsageError(exc.format_message(), exc.ctx) from None


def _precision_option(action: Callable[..., T]) -> Callable[..., T]:
    return click.option(
        "--precision", type=click.Choice(list(PRECISIONS)), default=None,
        help="Floating type of the generated C (default: the model file's "
        "codegen.precision, else double).")(action)


def _reference_options(action: Callable[..., T]) -> Callable[..., T]:
    """``--reference`` (required), ``--duration`` and ``--hold-last`` of the closed-loop
    commands."""
    action = click.option("--hold-last", is_flag=True, default=False,
                          help="With a --duration beyond the reference's last time: hold its "
                          "last row (without it, such a duration is an error).")(action)
    action = click.option("--duration", type=_Seconds(), default=None, help="Time to "
                          "simulate in the model's time unit (units.time, default s), a finite "
                          "number >= 0 (default: the whole reference); at "
                          f"most {MAX_SAMPLES:,} samples (fewer for a large model, see "
                          "docs/model-file.md).")(action)
    return click.option("--reference", "reference_csv", default=None,
                        type=click.Path(dir_okay=False),
                        help="CSV with a 't' column and one column per output (default, as "
                        "for bench: the model's sibling <name>_reference.csv).")(action)


def _formulation_option(action: Callable[..., T]) -> Callable[..., T]:
    return click.option(
        "--formulation", type=click.Choice(list(FORMULATION_KINDS)), default=None,
        help="condensed: the dense QP in input increments; sparse: the stage-wise QP, solved "
        "by the ipm backend (default) or osqp (default: the model file's mpc.formulation, else "
        "auto: sparse when the condensed Hessian's condition at the initial state exceeds "
        "1e10).")(action)


def _formulation_backend(written: Backend, backend: Backend | None,
                         formulation: FormulationKind | None) -> Backend | None:
    """``--formulation`` as the backend it implies: the model file's backend (``written``)
    when it solves that QP, else the QP's default one (sparse: ``ipm``). With ``--backend``
    too, the backend must solve that QP (``osqp`` solves both)."""
    if formulation is None:
        return backend
    if backend is not None:
        if not serves(backend, formulation):
            raise click.UsageError(f"--backend {backend} solves the "
                                   f"{' and '.join(kinds(backend))} QP, not the "
                                   f"{formulation} one")
        return backend
    return written if serves(written, formulation) else default_backend(formulation)


def _overridden(spec: ModelSpec, backend: Backend | None,
                formulation: FormulationKind | None) -> ModelSpec:
    """``spec`` with the ``--backend`` and ``--formulation`` options applied (checked)."""
    return with_backend(spec, _formulation_backend(spec.solver.backend, backend, formulation),
                        formulation)


def _mode_option(action: Callable[..., T]) -> Callable[..., T]:
    return click.option(
        "--mode", type=click.Choice(list(MODES)), default=None,
        help="slmpc: linearize once at the measured state; ltv: along the shifted previous "
        "plan (default: the model file's mpc.mode, else slmpc).")(action)


def _allow_failures_option(action: Callable[..., T]) -> Callable[..., T]:
    return click.option(
        "--allow-failures", is_flag=True, default=False,
        help="Exit 0 even when steps did not solve (for studies that expect failures); "
        "without it such a run exits 1.")(action)


def _plant_options(action: Callable[..., T]) -> Callable[..., T]:
    """``--mismatch``, ``--noise`` and ``--delay``: the plant's effects, over the model file's
    ``plant`` section (slmpcgen/model/plant.py)."""
    action = click.option("--delay", type=click.IntRange(min=0), default=None, metavar="D",
                          help="Input delay in samples: the input computed from x_k is "
                          "applied at k+D (default: the model file's plant.delay, else 0)."
                          )(action)
    action = click.option("--noise", multiple=True, metavar="STATE=STD",
                          help="Additive measurement noise of a state, its standard deviation "
                          "(repeatable; over plant.noise).")(action)
    return click.option("--mismatch", multiple=True, metavar="NAME=VALUE|+10%",
                        help="The plant's value of a parameter, absolute or relative to the "
                        "model's (repeatable; over plant.parameters).")(action)


def _real(precision: str | None) -> Real | None:
    return None if precision is None else PRECISIONS[precision]


@click.group(cls=_Group)
@click.version_option(package_name="slmpcgen")
@click.option("-q", "--quiet", is_flag=True, default=False,
              help="No progress bars (they are off anyway when stderr is not a terminal).")
def main(quiet: bool) -> None:
    """slmpcgen: successive-linearization MPC from a YAML model file to embedded C."""


def _stderr_is_terminal() -> bool:
    return sys.stderr.isatty()


def _progress_wanted() -> bool:
    """Progress bars go to stderr when it is a terminal, unless ``slmpcgen --quiet``."""
    context = click.get_current_context(silent=True)
    quiet = bool(context is not None and context.find_root().params.get("quiet"))
    return not quiet and _stderr_is_terminal()


def _bar(label: str) -> Callable[[Iterable[int]], Iterator[int]]:
    """A progress function (``steps -> steps``) drawing a bar labelled ``label`` on stderr."""

    def progress(steps: Iterable[int]) -> Iterator[int]:
        with click.progressbar(steps, label=label, file=sys.stderr) as bar:
            yield from bar

    return progress


@main.command()
@click.argument("model", type=click.Path(dir_okay=False))
def check(model: str) -> None:
    """Validate MODEL.yaml and print a summary of the model and its QP."""

    def work() -> tuple[str, tuple[str, ...]]:
        spec = load_spec(model)
        symbolic = build_symbolic(spec)  # symbolic checks (constants, what never works)
        warnings = initial_state_warnings(symbolic, *initial_conditions(spec))
        numeric = NumericModel(symbolic)
        # the QP at the initial state, unless a warning already says it cannot be built there
        cond = float("inf") if warnings else initial_condition_number(spec, numeric)
        choice = choose(spec, spec.codegen.real)
        if not warnings and choice.kind == "condensed":
            found = conditioning_warning(spec, numeric, spec.codegen.real, cond)
            warnings += (found,) if found else ()
        text = summary(spec, symbolic)
        if cond < float("inf"):
            text += (f"\n  cond(P)     {cond:.2g}  condensed Hessian at the initial state "
                     f"(a condensed build warns above {DOUBLE_CONDITION_LIMIT:.0e} in double, "
                     f"{FLOAT_CONDITION_LIMIT:.0e} in float32)")
        text += f"\n  formulation {choice.describe()}"
        if choice.kind == "sparse":
            layout = make_layout(spec)
            n, nz, nv = layout.horizon, layout.stage_size, layout.stage_inputs
            rows = layout.horizon * layout.stage_rows
            stage = "[x; u_prev; s]" if layout.n_soft else "[x; u_prev]"
            inputs = "[du; e]" if layout.n_soft else "du"
            text += (f"\n  stage QP    {n * (nz + nv)} variables (each of the {n} "
                     f"stages: z = {stage}, {nz}, and {inputs}, {nv}), {n * nz} dynamics "
                     f"equalities, {rows} rows")
        return text, warnings

    text, warnings = _run(work)
    for warning in warnings:
        click.echo(f"warning: {warning}", err=True)
    click.echo(text)


def summary(spec: ModelSpec, symbolic: SymbolicModel | None = None) -> str:
    """What ``check`` prints: dimensions of the model and of the condensed QP (the symbolic
    model is built, and its checks run, unless it is given)."""
    if symbolic is None:
        build_symbolic(spec)  # symbolic checks (constant arithmetic, finiteness)
    layout = make_layout(spec)
    mass = spec.mass_matrix
    units = spec.units

    def named(names: Sequence[str]) -> str:
        return ", ".join(f"{n} [{units.unit(n)}]" if units.unit(n) else n for n in names)

    untracked = [n for n, _ in spec.untracked]
    lines = [
        f"model {spec.name}: {spec.file} (ok)",
        f"  states      {spec.nx:4d}  {named(spec.states)}",
        f"  inputs      {spec.nu:4d}  {named(spec.inputs)}",
        f"  outputs     {spec.ny:4d}  {named(spec.output_names)}"
        + (f" (not tracked: {named(untracked)})" if untracked else ""),
        f"  constraints {len(spec.constraints):4d}  "
        f"{named([c.name for c in spec.constraints]) or '-'}",
        f"  mass matrix {'-' if mass is None else f'{len(mass.states)}x{len(mass.states)}'}",
        f"  horizon     {spec.mpc.horizon:4d}  steps of {spec.mpc.sample_time:g} {units.time} "
        f"({spec.mpc.horizon * spec.mpc.sample_time:g} {units.time})",
        f"  QP          {layout.n_var} variables, {layout.n_con} constraint rows "
        f"({layout.n_g_rows} state/output, {layout.n_u_rows} input)",
    ]
    extra = [what for what, on in (("terminal weights at k+N", spec.mpc.terminal_weights),
                                   ("input weights", spec.mpc.input_weights),
                                   ("LQR terminal cost", spec.mpc.terminal)) if on is not None]
    if extra:
        lines.append(f"  cost        Q, R, {', '.join(extra)}; a row of r has {layout.nr} "
                     f"columns")
    if layout.terminal_cost is not None:
        lines.append(f"  terminal    LQR cost-to-go of the linearization at the initial state "
                     f"(its closed loop contracts by {layout.terminal_cost.radius:.3g} per step)")
    if spec.mpc.scaling is not None:
        named_scales = [f"{n} / {f:g}" for n, f in zip(
            (*spec.states, *spec.inputs), (*spec.mpc.scaling.states, *spec.mpc.scaling.inputs))
            if f != 1.0]
        lines.append(f"  scaling     the QP's variables {', '.join(named_scales) or '(all 1)'} "
                     "(the API in physical units)")
    runtime = []
    if spec.runtime_parameters:
        runtime.append(f"parameters {', '.join(r.name for r in spec.runtime_parameters)}")
    if spec.codegen.runtime:
        runtime.append(", ".join(spec.codegen.runtime))
    if runtime:
        lines.append(f"  runtime     {'; '.join(runtime)} (setters in {spec.name}.h)")
    return "\n".join(lines)


@main.command()
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(file_okay=False), default=None,
              help="Output folder (default: generated/<name>/).")
@click.option("--backend", type=click.Choice(list(BACKENDS)), default=None,
              help="QP solver of the generated controller (default: the model file's "
              "solver.backend).")
@_formulation_option
@_precision_option
@_mode_option
def build(model: str, output: str | None, backend: Backend | None,
          formulation: FormulationKind | None, precision: str | None,
          mode: Mode | None) -> None:
    """Generate the dependency-free C controller of MODEL.yaml.

    The output folder must not exist, be empty or hold an earlier build (its manifest
    slmpcgen.json); no file of the user's there is replaced or removed.
    """

    def work() -> tuple[ModelSpec, Generated, str | None]:
        spec = _overridden(load_spec(model), backend, formulation)
        folder = Path(output) if output is not None else Path("generated") / spec.name
        real = _real(precision) or spec.codegen.real
        result = generate(spec, folder, real=real, mode=mode)
        kind = resolve(spec, real).mpc.formulation
        advice = None if kind == "sparse" else conditioning_warning(
            spec, NumericModel(build_symbolic(spec)), real)
        return spec, result, advice

    spec, result, advice = _run(work)
    if advice is not None:
        click.echo(f"warning: {advice}", err=True)
    ours = [f for f in result.files if f.parent == result.folder]
    solver = [f for f in result.files if f.parent != result.folder]
    click.echo(f"wrote {len(result.files)} files to {result.folder}/ (listed with their "
               "sha256 in its slmpcgen.json)")
    for f in ours:
        click.echo(f"  {f.name}")
    if solver:
        click.echo(f"  osqp/ ({len(solver)} files: OSQP's embedded solver and its LICENSE)")
    if result.removed:
        click.echo(f"removed {len(result.removed)} files of the folder's previous build that "
                   "this one does not make")
    total = result.workspace_bytes + result.solver_bytes
    click.echo(f"static RAM: workspace {result.workspace_bytes} B + solver data "
               f"{result.solver_bytes} B = {total} B ({total / 1024:.1f} KiB)")
    click.echo(f"generated in {result.seconds:.2f} s")
    # Cortex-M4F flash and RAM: an optional measurement of a controller already written, so a
    # cross toolchain that cannot build (no newlib, a broken install) is a warning, not exit 2
    try:
        cross = cross_build(result.folder, spec.name)
    except (SlmpcgenError, OSError) as exc:
        click.echo(f"warning: Cortex-M4F size not measured: {exc}", err=True)
        return
    click.echo(cross.summary() if cross else f"Cortex-M4F: {tool('gcc')} not found, no flash/RAM")


@main.command(name="simulate")
@click.argument("model", type=click.Path(dir_okay=False))
@_reference_options
@click.option("--csv", "csv_out", type=click.Path(dir_okay=False), default=None,
              help="Write the trajectory to this CSV file.")
@click.option("--figure", "figure_out", type=click.Path(dir_okay=False), default=None,
              help="Write a PNG: outputs and references, inputs and bounds, constraint "
              "margins, the solver status of each step (needs matplotlib).")
@click.option("--controller", type=click.Choice(["reference", "c"]), default="reference",
              show_default=True, help="The numpy reference, or the generated C (built into a "
              "temporary folder and loaded with cffi).")
@click.option("--backend", type=click.Choice(list(BACKENDS)), default=None,
              help="With --controller c: the generated QP solver (default: the model file's).")
@_formulation_option
@click.option("--param", "params", multiple=True, metavar="NAME=VALUE",
              help="A runtime parameter's value (parameters: {value: .., runtime: true}) for "
              "the controller and the plant; repeat for several.")
@_precision_option
@_mode_option
@_plant_options
@click.option("--seed", type=click.IntRange(min=0, max=MAX_SEED), default=None,
              help="Seed of the plant's noise and white disturbances (default: the model "
              "file's plant.seed, else 0).")
@click.option("--initial", multiple=True, metavar="STATE=VALUE",
              help="Initial state of one state in place of the model file's (repeatable).")
@_allow_failures_option
def simulate_command(model: str, reference_csv: str | None, duration: float | None,
                     hold_last: bool, csv_out: str | None, figure_out: str | None,
                     controller: str, backend: Backend | None,
                     formulation: FormulationKind | None, params: tuple[str, ...],
                     precision: str | None, mode: Mode | None, mismatch: tuple[str, ...],
                     noise: tuple[str, ...], delay: int | None, seed: int | None,
                     initial: tuple[str, ...], allow_failures: bool) -> None:
    """Closed loop of MODEL.yaml against the nonlinear plant.

    The plant is the model, or what the model file's plant section and the plant options make
    of it (mismatch, noise, delay); the controller keeps the nominal model.

    Exit status 1 when a step did not solve (an error or not-solved status), after the metrics:
    a closed loop that ran on unsolved QPs is not a result to build on unless it is expected
    (--allow-failures).
    """

    def work() -> tuple[ModelSpec, SimulationResult]:
        if figure_out is not None:  # before the slow part
            from slmpcgen.tools.compare import check_output, require_matplotlib

            require_matplotlib()
            check_output(figure_out)
        spec = load_spec(model)
        reference = load_reference(find_reference(model, spec, reference_csv), spec,
                                   duration, hold_last)  # before the slow part
        numeric = NumericModel(build_symbolic(spec))
        values = runtime_values(spec, params)
        if params:  # the plant and the numpy reference at these values
            numeric = numeric.with_parameters(values)
        x0, u0 = initial_conditions(spec)
        x0 = initial_state(spec.states, x0, initial)
        effects = with_options(spec.plant, dict(spec.parameters), spec.states, mismatch,
                               noise, delay, seed)
        plant = make_plant(spec, numeric, effects)
        show = len(reference.t) > 200 and _progress_wanted()
        spec = _overridden(spec, backend, formulation)
        with tempfile.TemporaryDirectory(prefix="slmpcgen-") as tmp:
            chosen: Controller
            if controller == "c":
                folder = Path(tmp) / spec.name
                generate(spec, folder, real=_real(precision), mode=mode)
                generated_c = GeneratedController(folder, Path(tmp) / "build")
                if params:  # kept through the closed loop's reset
                    generated_c.set_parameters(values)
                chosen = generated_c
            else:  # the numpy reference of the formulation
                spec = resolve(spec, _real(precision))
                chosen = formulation_of(mode or spec.mpc.mode,
                                        spec.mpc.formulation).reference(spec, numeric)
            return spec, simulate(spec, numeric, chosen, reference, x0, u0,
                                  progress=_bar("simulating") if show else None, plant=plant)

    spec, result = _run(work)
    label = "generated C (cffi)" if controller == "c" else "reference controller (numpy + osqp)"
    if controller == "c":
        label = f"generated C, {precision or spec.codegen.precision} (cffi)"
    chosen_mode = mode or spec.mpc.mode
    if chosen_mode != "slmpc":
        label += f", mode {chosen_mode}"
    if csv_out is not None:
        try:
            write_trajectory(csv_out, spec, result)
        except OSError as exc:
            click.echo(f"error: {escaped(csv_out)}: cannot write ({exc.strerror})", err=True)
            sys.exit(EXIT_USAGE)
        click.echo(f"wrote {escaped(csv_out)} ({len(result.t)} rows)")
    if figure_out is not None:
        from slmpcgen.tools.figures import write_simulation_figure

        _run(lambda: write_simulation_figure(spec, result, label, figure_out))
        click.echo(f"wrote {escaped(figure_out)}")
    click.echo(metrics_table(spec, result, label, allow_failures))
    if result.metrics.failures and not allow_failures:
        sys.exit(EXIT_FAILED)


def _not_solved(counts: Sequence[tuple[str, int]]) -> str:
    """What the steps that did not solve applied: ``0 not solved``, or the split between an
    iterate applied and the previous input held."""
    applied = sum(n for s, n in counts if status_class(s) == 1)
    held = sum(n for s, n in counts if status_class(s) == 2)
    if not applied + held:
        return "0 not solved"
    return (f"{applied + held} not solved: the solver's iterate applied at {applied}, "
            f"the previous input held at {held}")


def failures_line(failed: int, steps: int, allow_failures: bool) -> str:
    """The last line of the ``simulate`` table: how many steps failed, and what that makes the
    exit status."""
    if not failed:
        return f"every step solved ({steps} of {steps})"
    what = f"{failed} of {steps} steps not solved (an error or not-solved status)"
    return f"{what}; allowed by --allow-failures" if allow_failures else \
        f"FAILED: {what}; exit status {EXIT_FAILED} (--allow-failures: 0)"


def metrics_table(spec: ModelSpec, result: SimulationResult,
                  label: str = "reference controller (numpy + osqp)",
                  allow_failures: bool = False) -> str:
    """The table ``simulate`` prints; its last line counts the steps that did not solve."""
    m = result.metrics
    units = spec.units
    duration = (result.t[-1] if len(result.t) else 0.0) * units.time_shown().factor
    outputs = [units.shown(n) for n in m.output_names]
    bounded = [(units.shown(c.name), c.name, c.bound, v)
               for c, v in zip(spec.constraints, m.max_violation)]
    bounded += [(units.shown(n), n + " (in)", b, v)
                for n, b, v in zip(m.input_names, spec.input_bounds, m.max_input_violation)]
    width = max(12, *(len(sh.label(n)) + 2 for sh, n in zip(outputs, m.output_names)),
                *(len(sh.label(n)) + 2 for sh, n, _, _ in bounded))
    lines = [f"closed loop: {spec.name}, {len(result.t)} steps ({duration:g} "
             f"{units.time_shown().unit}), {label}"]
    if result.plant is not None:
        lines.append("plant: " + "; ".join(result.plant.effects()))
    lines += ["", f"{'output':<{width}}{'RMSE':>14}{'max |error|':>14}"]
    for sh, name, rmse, worst in zip(outputs, m.output_names, m.rmse, m.max_abs_error):
        lines.append(f"{sh.label(name):<{width}}{rmse * sh.factor:>14.6g}"
                     f"{worst * sh.factor:>14.6g}")
    lines += ["", f"{'constraint':<{width}}{'min':>12}{'max':>12}{'max violation':>16}"]
    for sh, name, b, v in bounded:
        lo = "-inf" if b.lower is None else f"{b.lower * sh.factor:g}"
        hi = "inf" if b.upper is None else f"{b.upper * sh.factor:g}"
        lines.append(f"{sh.label(name):<{width}}{lo:>12}{hi:>12}{v * sh.factor:>16.3g}")
    lines += ["", "solver status: " + ", ".join(f"{s} {n}" for s, n in m.status_counts)
              + f" ({_not_solved(m.status_counts)})",
              f"step time [us]: median {m.step_seconds_median * 1e6:.0f}, "
              f"p90 {m.step_seconds_p90 * 1e6:.0f}, max {m.step_seconds_max * 1e6:.0f}",
              failures_line(m.failures, len(result.t), allow_failures)]
    return "\n".join(lines)


@main.command(name="bench")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("--reference", "reference_csv", type=click.Path(dir_okay=False), default=None,
              help="Reference CSV (default: the model's sibling <name>_reference.csv).")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Control steps to record and replay (default: the whole reference).")
@click.option("--repeat", type=click.IntRange(min=1, max=MAX_REPEAT), default=3,
              show_default=True,
              help="Replays of every step on each side; the per-step minimum is kept.")
@click.option("--generated", type=click.Path(file_okay=False), default=None,
              help="Benchmark this generated folder (default: generate into a temporary one).")
@click.option("--backend", type=click.Choice(list(BACKENDS)), default=None,
              help="QP solver to generate and time (default: the model file's).")
@_formulation_option
@_precision_option
@_mode_option
def bench_command(model: str, reference_csv: str | None, steps: int | None, repeat: int,
                  generated: str | None, backend: Backend | None,
                  formulation: FormulationKind | None, precision: str | None,
                  mode: Mode | None) -> None:
    """Time one control step of the generated C, stage by stage, against the reference.

    Exit status 1, after the table, when the C inputs differ from the reference's beyond the
    printed tolerance or a C step returned an error status.
    """
    from slmpcgen.tools import bench

    show = _progress_wanted()
    result = _run(lambda: bench.run_bench(
        model, reference_csv, steps, repeat, generated,
        progress=_bar("recording") if show else None,
        backend=backend if formulation is None else _formulation_backend(
            load_spec(model).solver.backend, backend, formulation), formulation=formulation,
        real=_real(precision), mode=mode))
    click.echo(bench.format_table(result))
    if bench.failures(result):
        sys.exit(EXIT_FAILED)


@main.command(name="validate")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("--points", type=click.IntRange(max=MAX_POINTS), default=20, show_default=True,
              help=f"Seeded points per class (box and near), 1 to {MAX_POINTS:,}.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the points, an integer >= 0.")
@click.option("--generated", type=click.Path(file_okay=False), default=None,
              help="Validate this generated folder (default: build into a temporary one).")
@click.option("--tol", multiple=True, metavar="STAGE=VALUE",
              help="Override a stage's tolerance (repeatable).")
@click.option("--backend", type=click.Choice(list(BACKENDS)), default=None,
              help="The QP solver of the fresh build (default: the model file's); not with "
              "--generated.")
@_formulation_option
@_precision_option
def validate_command(model: str, points: int, seed: int, generated: str | None,
                     tol: tuple[str, ...], backend: Backend | None,
                     formulation: FormulationKind | None, precision: str | None) -> None:
    """Check the generated C of MODEL.yaml stage by stage against the reference."""
    from slmpcgen.tools import validate

    show = _progress_wanted()
    report = _run(lambda: validate.validate_model(
        model, points, seed, generated, tol, _real(precision),
        _bar("validating") if show else None,
        backend=backend if formulation is None else _formulation_backend(
            load_spec(model).solver.backend, backend, formulation), formulation=formulation))
    click.echo(validate.format_report(report))
    sys.exit(0 if report.passed else 1)


@main.command(name="compare")
@click.argument("model", type=click.Path(dir_okay=False))
@_reference_options
@click.option("--figure", "figure_out", type=click.Path(dir_okay=False), default=None,
              help="Write the outputs, constrained states and inputs of every run as PNG.")
@click.option("--markdown", "markdown_out", type=click.Path(dir_okay=False), default=None,
              help="Write the table as Markdown.")
@click.option("--no-nmpc", is_flag=True, default=False,
              help="Leave out the NMPC baseline (it needs CasADi: slmpcgen[nmpc]).")
@click.option("--sqp-iterations", "sqp_iterations", default=None, metavar="K[,K...]",
              help="The SQP rows' iteration bounds, one row each (1,2,3); default: the model "
                   "file's mpc.sqp_iterations in mode sqp, else 3.")
@_allow_failures_option
def compare_command(model: str, reference_csv: str | None, duration: float | None,
                    hold_last: bool, figure_out: str | None, markdown_out: str | None,
                    no_nmpc: bool, sqp_iterations: str | None, allow_failures: bool) -> None:
    """Closed loops of the generated SLMPC, LTV and SQP controllers and the NMPC baseline.

    Exit status 1 when a closed loop has steps that did not solve, after the table and the
    files (the rule of simulate; --allow-failures keeps 0).
    """
    from slmpcgen.tools import compare
    from slmpcgen.tools.casadi_model import NmpcUnavailableError

    controllers = tuple(c for c in compare.CONTROLLERS if not (no_nmpc and c == "nmpc"))
    bounds: tuple[int, ...] = ()
    if sqp_iterations is not None:
        try:
            bounds = tuple(int(k) for k in sqp_iterations.split(","))
        except ValueError:
            bounds = ()
        if not bounds or any(not 1 <= k <= MAX_SQP_ITERATIONS for k in bounds) \
                or len(set(bounds)) != len(bounds):
            raise click.BadParameter(f"{sqp_iterations!r}: expected distinct integers in "
                                     f"[1, {MAX_SQP_ITERATIONS}] separated by commas",
                                     param_hint="--sqp-iterations")

    def work() -> compare.CompareResult:
        if figure_out is not None:
            compare.require_matplotlib()
        for out in (figure_out, markdown_out):
            if out is not None:
                compare.check_output(out)
        try:
            return compare.run_compare(model, reference_csv, duration, controllers,
                                       progress=progress if _progress_wanted() else None,
                                       hold_last=hold_last, sqp_iterations=bounds)
        except NmpcUnavailableError as exc:
            raise NmpcUnavailableError(f"{exc} (or leave the baseline out: --no-nmpc)") \
                from None

    def progress(label: str, steps: Iterable[int]) -> Iterator[int]:
        with click.progressbar(steps, label=label, file=sys.stderr) as bar:
            yield from bar

    result = _run(work)
    click.echo(compare.format_table(result))
    failed = compare.failed_steps(result)
    steps = len(result.runs[0].result.t)
    what = "steps not solved (an error or not-solved status): " + "; ".join(
        f"{label} {n} of {steps}" for label, n in failed)
    click.echo(f"every step of every closed loop solved ({steps} steps each)" if not failed
               else f"{what}; allowed by --allow-failures" if allow_failures
               else f"FAILED: {what}; exit status {EXIT_FAILED} (--allow-failures: 0)")
    if markdown_out is not None:
        _run(lambda: compare.write_markdown(result, markdown_out))
        click.echo(f"wrote {markdown_out}")
    if figure_out is not None:
        _run(lambda: compare.write_figure(result, figure_out))
        click.echo(f"wrote {figure_out}")
    if failed and not allow_failures:
        sys.exit(EXIT_FAILED)


@main.command(name="sweep")
@click.argument("model", type=click.Path(dir_okay=False))
@_reference_options
@click.option("--runs", type=click.IntRange(min=1, max=MAX_RUNS), required=True,
              help="Closed loops to run.")
@click.option("--seed", type=click.IntRange(min=0, max=MAX_SEED), default=0, show_default=True,
              help="Seed of the draws: run i draws from SeedSequence(SEED).spawn(...)[i].")
@click.option("--vary", multiple=True, metavar="NAME=LOW:HIGH|NAME~STD",
              help="A parameter of the plant or x0.STATE, drawn uniformly in [LOW, HIGH] or "
              "normally with STD; deviations from the nominal, relative with % (repeatable).")
@_plant_options
@click.option("--controller", type=click.Choice(["c", "reference"]), default="c",
              show_default=True, help="The generated C (built once, sent to every worker) or "
              "the numpy reference.")
@click.option("--backend", type=click.Choice(list(BACKENDS)), default=None,
              help="With --controller c: the generated QP solver (default: the model file's).")
@_precision_option
@_mode_option
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Dask LocalCluster worker processes (default: one per core); 0 runs "
              "every closed loop in this process, one after the other.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on this Dask cluster instead of a local one.")
@click.option("--csv", "csv_out", type=click.Path(dir_okay=False), default=None,
              help="Write one row per run (draws, metrics, status, message).")
@click.option("--figure", "figure_out", type=click.Path(dir_okay=False), default=None,
              help="Write a PNG histogram of each output's RMSE (needs matplotlib).")
@_allow_failures_option
def sweep_command(model: str, reference_csv: str | None, duration: float | None,
                  hold_last: bool, runs: int, seed: int, vary: tuple[str, ...],
                  mismatch: tuple[str, ...], noise: tuple[str, ...], delay: int | None,
                  controller: str, backend: Backend | None, precision: str | None,
                  mode: Mode | None, workers: int | None, scheduler: str | None,
                  csv_out: str | None, figure_out: str | None, allow_failures: bool) -> None:
    """Monte-Carlo closed loops of MODEL.yaml with drawn plant parameters and initial states.

    Exit status 1, after the summary and the files, when a run stopped or had steps that did
    not solve (--allow-failures: 0).
    """
    from slmpcgen.tools.sweep import ControllerKind, SweepSettings, run_sweep
    from slmpcgen.tools.sweep.report import summary, write_csv, write_histogram

    settings = SweepSettings(
        model=model, runs=runs, reference=reference_csv, duration=duration,
        hold_last=hold_last, seed=seed, vary=vary, mismatch=mismatch, noise=noise,
        delay=delay, controller=cast(ControllerKind, controller), mode=mode, backend=backend,
        precision=cast(Precision | None, precision), workers=workers, scheduler=scheduler)

    def work() -> Any:
        from slmpcgen.tools.figures import check_output, require_matplotlib

        if figure_out is not None:  # before the slow part
            require_matplotlib()
        for out in (csv_out, figure_out):
            if out is not None:
                check_output(out)
        return run_sweep(settings, progress=_bar("sweeping") if _progress_wanted() else None)

    result = _run(work)
    if csv_out is not None:
        _run(lambda: write_csv(result, csv_out))
        click.echo(f"wrote {escaped(csv_out)} ({len(result.rows)} rows)")
    if figure_out is not None:
        _run(lambda: write_histogram(result, figure_out))
        click.echo(f"wrote {escaped(figure_out)}")
    click.echo(summary(result, allow_failures))
    if (result.errors or result.failed) and not allow_failures:
        sys.exit(EXIT_FAILED)


def run() -> None:
    """The ``slmpcgen`` command: :func:`main` as a process of its own. A reader that stops
    early (``slmpcgen check MODEL | head``) ends it quietly, as it ends ``cat``: SIGPIPE's
    default action, not a BrokenPipeError message. (Not in :func:`main`, which tests invoke
    inside their own process.)"""
    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    main()


if __name__ == "__main__":  # pragma: no cover
    run()
