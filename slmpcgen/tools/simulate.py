"""Closed-loop simulation: a controller against the nonlinear plant, and the metrics of the run.

The plant is the model's own nonlinear dynamics integrated with ``scipy.integrate.solve_ivp``
(DOP853, rtol 1e-10, atol 1e-10: far below the controller's own errors, so the plant is exact for
every metric printed) under zero-order hold of each input over one sample. Metrics are taken at
the sampling instants ``t_k = k T_s``, ``k = 0..n-1``, where the controller measures the state.
A :class:`~slmpcgen.tools.plant.Plant` makes the plant differ from the model (the model file's
``plant`` section: mismatch, noise, delay, disturbances, saturation); metrics stay on its true
state.
"""

from __future__ import annotations

import csv
import math
import re
import time
from array import array
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.integrate import solve_ivp

from slmpcgen.arrays import Array
from slmpcgen.errors import ReferenceFileError, SimulationError, escaped, quoted
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.numeric import initial_conditions as initial_conditions  # re-exported
from slmpcgen.model.plant import PlantSpec
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.yamlio import read_limited
from slmpcgen.tools.plant import Plant

PLANT_RTOL = 1.0e-10
PLANT_ATOL = 1.0e-10
#: A reference CSV is read whole. The 16 s VSA reference is 72 KB (45 bytes a row); a million
#: rows of vsa_chain3's seven columns would be 95 MB.
MAX_REFERENCE_BYTES = 100_000_000
#: Samples of a closed loop: a million is 2.8 hours of simulated time at 10 ms, and hours of
#: computing at about 1 ms per step.
MAX_SAMPLES = 1_000_000
#: Stored trajectory values (samples x (n_x + n_u + 2 n_y + n_g + 2)): 20 million doubles are
#: 160 MB, which keeps a run's arrays and their temporaries below about a gigabyte.
MAX_TRAJECTORY_VALUES = 20_000_000


class Controller(Protocol):
    """What the closed loop needs of a controller (the reference, later the generated C)."""

    def reset(self, u_prev: Array) -> None: ...

    def step(self, x: Array, preview: Array) -> StepOutcome: ...


class StepOutcome(Protocol):
    """What the closed loop reads of a controller step."""

    @property
    def u(self) -> Array: ...

    @property
    def status(self) -> str: ...


@dataclass(frozen=True)
class Reference:
    """A reference trajectory resampled on the controller's grid ``t_k = k T_s``."""

    t: Array  # (n,)
    values: Array  # (n, n_y), in the order of the model's (tracked) outputs
    #: (n, n_u): the input references, when the model has ``mpc.input_weights``
    inputs: Array | None = None

    def preview(self, k: int, horizon: int) -> Array:
        """References at ``k+1..k+horizon``, the index clipped at the last sample (errata 10):
        the outputs' columns, then the inputs' when the model weights its inputs (row ``j``'s
        input references are for ``u_{k+j}``, the input acting over the interval that ends at
        ``k+1+j``, as for the outputs)."""
        idx = np.minimum(np.arange(k + 1, k + horizon + 1), len(self.t) - 1)
        if self.inputs is None:
            return self.values[idx]
        return np.hstack([self.values[idx], self.inputs[idx]])


@dataclass(frozen=True)
class Metrics:
    """What a closed-loop run is judged by."""

    output_names: tuple[str, ...]
    rmse: tuple[float, ...]
    max_abs_error: tuple[float, ...]
    constraint_names: tuple[str, ...]
    max_violation: tuple[float, ...]  # 0 when never violated, in the constraint's units
    input_names: tuple[str, ...]
    max_input_violation: tuple[float, ...]
    status_counts: tuple[tuple[str, int], ...]
    step_seconds_median: float
    step_seconds_p90: float
    step_seconds_max: float

    @property
    def failures(self) -> int:
        return sum(n for s, n in self.status_counts if s not in ("solved",))


@dataclass(frozen=True)
class SimulationResult:
    """Trajectories at the sampling instants and the metrics."""

    t: Array
    x: Array  # (n, n_x): the plant's state at t_k (see x_measured)
    u: Array  # (n, n_u): the controller's input for [t_k, t_k + T_s) (see u_applied)
    y: Array  # (n, n_y)
    r: Array  # (n, n_y)
    g: Array  # (n, n_g): constraint functions at t_k
    statuses: tuple[str, ...]
    step_seconds: Array
    metrics: Metrics
    #: The plant's effects when any was on (``None``: the model itself, measured exactly).
    plant: PlantSpec | None = None
    #: With effects on: the state the controller measured at t_k (``x`` plus the noise) and
    #: the input the plant received over [t_k, t_k + T_s) (delayed, saturated, disturbed);
    #: ``None`` otherwise (they are ``x`` and ``u``).
    x_measured: Array | None = None
    u_applied: Array | None = None


#: Statuses after which the step applies the solver's iterate (a stopped solver's best point):
#: the reference's OSQP statuses of that kind and the C's warning. Every other status other
#: than "solved" is an error, after which the step holds the previous input.
ITERATE_APPLIED = frozenset({"solved inaccurate", "maximum iterations reached",
                             "warn_not_solved"})


def status_class(status: str) -> int:
    """0 for a solved step, 1 when the step applied a stopped solver's iterate, 2 when it held
    the previous input (an error)."""
    return 0 if status == "solved" else 1 if status in ITERATE_APPLIED else 2


#: References of the examples that are not named ``<model>_reference.csv``.
KNOWN_REFERENCES: dict[str, str] = {"vsa_reaction_wheel": "vsa_reference_16s.csv"}


def find_reference(model_file: str | Path, spec: ModelSpec, explicit: str | Path | None) -> Path:
    """The reference CSV: ``explicit``, else the model file's sibling ``<name>_reference.csv``
    (``<name>`` the file's stem or the model's name), else the one of :data:`KNOWN_REFERENCES`.

    Raises
    ------
    ReferenceFileError
        Nothing was given and none of the candidates exists.
    """
    if explicit is not None:
        return Path(explicit)
    folder = Path(model_file).parent
    names = [f"{Path(model_file).stem}_reference.csv", f"{spec.name}_reference.csv"]
    if spec.name in KNOWN_REFERENCES:
        names.append(KNOWN_REFERENCES[spec.name])
    candidates = [folder / n for n in dict.fromkeys(names)]
    for path in candidates:
        if path.is_file():
            return path
    raise ReferenceFileError(f"{model_file}: no reference found (looked for "
                             f"{', '.join(str(c) for c in candidates)}): pass --reference "
                             f"REF.csv")


def load_reference(path: str | Path, spec: ModelSpec, duration: float | None,
                   hold_last: bool = False) -> Reference:
    """Read a reference CSV (``t`` and one column per output, named ``<output>`` or
    ``<output>_ref``) and resample it linearly on the grid ``k T_s`` up to ``duration``.

    A ``duration`` beyond the file's last time is refused unless ``hold_last`` (the last row
    is then held to the end).

    The file is read with a bounded read (a regular file of at most
    :data:`MAX_REFERENCE_BYTES`), and the grid is refused beyond :func:`max_samples` samples
    before anything of its size is allocated.
    """
    display = escaped(str(path))
    unit = spec.units.time
    if duration is not None and not (math.isfinite(duration) and duration >= 0.0):
        raise ReferenceFileError(f"--duration {duration}: must be a finite time >= 0 (in "
                                 f"{spec.units.time}, the model's time unit)")

    def fail(reason: str) -> ReferenceFileError:
        return ReferenceFileError(f"{display}: {reason}")

    raw = read_limited(Path(path), MAX_REFERENCE_BYTES, "a reference file", fail)
    try:
        text = raw.decode("utf-8-sig")  # a byte order mark (spreadsheets write one) is skipped
    except UnicodeDecodeError:
        raise fail("file is not UTF-8 text") from None
    del raw
    reader = csv.reader(_lines(text))
    try:
        first = next(reader, None)
        header = [h.strip() for h in first] if first is not None else []
        if not header:
            raise fail("expected a header and at least one row")
        if "t" not in header:
            raise fail(f"no 't' column (columns: {_columns(header)})")
        columns = []
        for name in spec.output_names:
            for candidate in (name, f"{name}_ref"):
                if candidate in header:
                    columns.append(header.index(candidate))
                    break
            else:
                raise fail(f"no column '{name}' or '{name}_ref' for output '{name}' "
                           f"(columns: {_columns(header)})")
        if spec.mpc.input_weights is not None:
            for name in spec.inputs:
                if f"{name}_ref" not in header:
                    raise fail(f"no column '{name}_ref' for the reference of input '{name}' "
                               "(mpc.input_weights is set: write each input's reference, 0 for "
                               f"a pure effort cost; columns: {_columns(header)})")
                columns.append(header.index(f"{name}_ref"))
        used = [header.index("t"), *columns]
        values = array("d")
        for row in reader:
            if not row:
                continue
            for i in used:
                if i >= len(row):
                    raise fail(f"line {reader.line_num}: no value in column "
                               f"{quoted(header[i], 60)} (the row has {len(row)} fields)")
                try:
                    values.append(float(row[i]))
                except ValueError:
                    raise fail(f"line {reader.line_num}: column {quoted(header[i], 60)}: "
                               f"{quoted(row[i], 60)} is not a number") from None
    except csv.Error as exc:
        raise fail(f"line {reader.line_num}: not a CSV row ({escaped(exc, 100)})") from None
    del text
    if not values:
        raise fail("expected a header and at least one row")
    data = np.frombuffer(values, dtype=float).reshape(-1, len(used))
    if not np.all(np.isfinite(data)):
        raise fail("non-finite value")
    t_ref = data[:, 0]
    if t_ref[0] != 0.0 or np.any(np.diff(t_ref) <= 0):
        raise fail("'t' must start at 0 and increase strictly")
    if duration is not None and duration > t_ref[-1] and not hold_last:
        raise fail(f"--duration {duration:g} {unit} is beyond the reference's last time "
                   f"{t_ref[-1]:g} {unit}: shorten it, or hold the last row with --hold-last")
    end = float(t_ref[-1]) if duration is None else duration
    what = f"--duration {duration:g} {unit}" if duration is not None else \
        f"{display}: the last time {end:g} {unit}"
    n = samples(spec, end, what)
    t = np.arange(n, dtype=np.float64) * spec.mpc.sample_time
    resampled = np.column_stack([np.interp(t, t_ref, data[:, j + 1])
                                 for j in range(len(columns))])
    if spec.mpc.input_weights is None:
        return Reference(t=t, values=resampled)
    return Reference(t=t, values=resampled[:, :spec.ny], inputs=resampled[:, spec.ny:])


def runtime_values(spec: ModelSpec, items: Sequence[str]) -> Array:
    """The runtime parameters' values with ``NAME=VALUE`` items (``simulate --param``) applied
    over the model file's, in declared order; a one-line error for an unknown name, a
    parameter that is not a runtime one, or a value that is not a finite number."""
    names = [r.name for r in spec.runtime_parameters]
    values = [r.value for r in spec.runtime_parameters]
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep:
            raise SimulationError(f"--param {escaped(item, 60)}: expected NAME=VALUE")
        if name not in names:
            constant = name in dict(spec.parameters)
            raise SimulationError(
                f"--param {escaped(item, 60)}: " + (
                    f"{quoted(name)} is a constant of the generated C (write it "
                    "{value: .., runtime: true} in the model file)" if constant else
                    f"{quoted(name)} is not a parameter (runtime parameters: "
                    f"{', '.join(names) or 'none'})"))
        try:
            value = float(text)
        except ValueError:
            raise SimulationError(f"--param {escaped(item, 60)}: {quoted(text, 40)} is not a "
                                  "number") from None
        if not math.isfinite(value):
            raise SimulationError(f"--param {escaped(item, 60)}: must be finite")
        values[names.index(name)] = value
    return np.array(values, dtype=float)


def max_samples(spec: ModelSpec) -> int:
    """The most samples a closed loop of ``spec`` may have: :data:`MAX_SAMPLES`, and fewer when
    the model is so large that its trajectories would pass :data:`MAX_TRAJECTORY_VALUES`."""
    per_sample = spec.nx + spec.nu + 2 * spec.ny + len(spec.constraints) + 2
    return max(1, min(MAX_SAMPLES, MAX_TRAJECTORY_VALUES // per_sample))


def samples(spec: ModelSpec, end: float, what: str) -> int:
    """The number of samples ``k T_s`` in ``[0, end]``, refused (``what`` names ``end``) beyond
    :func:`max_samples`, before any array of that size exists."""
    ts = spec.mpc.sample_time
    limit = max_samples(spec)
    count = end / ts + 1e-9
    if not math.isfinite(count) or count >= limit:
        raise ReferenceFileError(
            f"{what} at the sample time {ts:g} {spec.units.time} is {count + 1:.4g} samples, "
            f"more than the {limit} a closed loop of this model may have: shorten it (--duration)")
    return math.floor(count) + 1


def _lines(text: str) -> Iterator[str]:
    """The lines of ``text`` (each with its ``\\n``, ``\\r\\n`` or ``\\r``), one at a time: what
    the csv reader would read from a file opened with ``newline=""``, without a list of them."""
    for match in _LINE.finditer(text):
        if match.group():
            yield match.group()


_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n|$)")


def _columns(header: list[str]) -> str:
    """The header of a reference CSV as one line of a message (each name escaped, at most 20)."""
    shown = [escaped(h, 60) for h in header[:20]]
    more = f", ... ({len(header)} columns)" if len(header) > 20 else ""
    return ", ".join(shown) + more


def simulate(spec: ModelSpec, model: NumericModel, controller: Controller, reference: Reference,
             x0: Array, u0: Array, progress: Callable[[Iterable[int]], Iterator[int]] | None
             = None, disturbance: Callable[[int, Array], Array] | None = None,
             plant: Plant | None = None) -> SimulationResult:
    """Run the closed loop over the reference's grid and measure it.

    ``plant``, when given, is what the loop runs against (:mod:`slmpcgen.tools.plant`: its own
    parameter values, measurement noise, input delay, disturbances, saturation); without it,
    ``model`` itself, measured exactly. The metrics are taken on the true plant state.

    ``disturbance(k, x)``, when given, returns the plant state at ``t_{k+1}`` in place of the
    integrated ``x`` (an impulse is a jump of the rates): the world disagreeing with the model.
    """
    n, ts, horizon = len(reference.t), spec.mpc.sample_time, spec.mpc.horizon
    unit = spec.units.time
    xs = np.zeros((n, spec.nx))
    us = np.zeros((n, spec.nu))
    statuses: list[str] = []
    seconds = np.zeros(n)
    controller.reset(u0)
    x = np.array(x0, dtype=float)
    effects = plant is not None and not plant.spec.ideal
    true_model = model if plant is None else plant.model
    run = plant.start(spec, n, u0) if plant is not None and effects else None
    measured = np.zeros((n, spec.nx)) if run is not None else None
    applied = np.zeros((n, spec.nu)) if run is not None else None

    def rhs(_: float, state: Array, u: Array) -> Array:
        return true_model.dynamics(state, u)

    steps: Iterable[int] = range(n)
    for k in (progress(steps) if progress is not None else steps):
        if not np.all(np.isfinite(x)):
            raise SimulationError(f"plant state is not finite at t = {reference.t[k]:.4f} {unit}")
        xs[k] = x
        seen = x if run is None else run.measured(k, x)
        if measured is not None:
            measured[k] = seen
        start = time.perf_counter()
        try:
            result = controller.step(seen, reference.preview(k, horizon))
        except SimulationError as exc:
            raise SimulationError(f"at t = {reference.t[k]:.4f} {unit}: {exc}") from None
        seconds[k] = time.perf_counter() - start
        u = np.asarray(result.u, dtype=float)
        statuses.append(str(result.status))
        us[k] = u
        if run is not None and applied is not None:
            u = applied[k] = run.applied(k, u)
        if k == n - 1:
            break
        try:
            sol = solve_ivp(rhs, (0.0, ts), x, method="DOP853", rtol=PLANT_RTOL,
                            atol=PLANT_ATOL, args=(u,))
        except np.linalg.LinAlgError:
            raise SimulationError(f"the mass matrix of the plant is singular during "
                                  f"t = {reference.t[k]:.4f} .. {reference.t[k] + ts:.4f} {unit}") \
                from None
        if not sol.success:
            raise SimulationError(f"plant integration failed at t = {reference.t[k]:.4f} {unit}: "
                                  f"{sol.message}")
        x = sol.y[:, -1]
        if disturbance is not None:
            x = np.asarray(disturbance(k, x.copy()), dtype=float)

    # Outputs and constraint functions at t_k with the input that acted up to t_k (the
    # convention of the prediction, see slmpcgen.formulations.layout): u_{k-1}, and u0 at k = 0.
    acting = np.vstack([np.asarray(u0, dtype=float)[None, :],
                        (us if applied is None else applied)[:-1]])
    ys = np.array([true_model.outputs(xs[k], acting[k]) for k in range(n)])
    gs = np.array([true_model.constraints(xs[k], acting[k]) for k in range(n)]).reshape(n, -1)
    metrics = measure(spec, ys, reference.values, gs, us, statuses, seconds)
    return SimulationResult(t=reference.t, x=xs, u=us, y=ys, r=reference.values, g=gs,
                            statuses=tuple(statuses), step_seconds=seconds, metrics=metrics,
                            plant=plant.spec if effects and plant is not None else None,
                            x_measured=measured, u_applied=applied)


def measure(spec: ModelSpec, y: Array, r: Array, g: Array, u: Array, statuses: list[str],
            seconds: Array) -> Metrics:
    """Tracking errors, constraint violations on the plant, solver statuses and timings."""
    err = y - r
    lows = np.array([-np.inf if c.bound.lower is None else c.bound.lower
                     for c in spec.constraints])
    ups = np.array([np.inf if c.bound.upper is None else c.bound.upper for c in spec.constraints])
    viol = np.maximum(np.maximum(lows - g, g - ups), 0.0).max(axis=0) if len(g) else \
        np.zeros(len(spec.constraints))
    ulow = np.array([-np.inf if b.lower is None else b.lower for b in spec.input_bounds])
    uup = np.array([np.inf if b.upper is None else b.upper for b in spec.input_bounds])
    uviol = np.maximum(np.maximum(ulow - u, u - uup), 0.0).max(axis=0)
    counts = Counter(statuses)
    return Metrics(
        output_names=spec.output_names,
        rmse=tuple(float(v) for v in np.sqrt(np.mean(err**2, axis=0))),
        max_abs_error=tuple(float(v) for v in np.abs(err).max(axis=0)),
        constraint_names=tuple(c.name for c in spec.constraints),
        max_violation=tuple(float(v) for v in np.atleast_1d(viol)),
        input_names=spec.inputs,
        max_input_violation=tuple(float(v) for v in uviol),
        status_counts=tuple(sorted(counts.items())),
        step_seconds_median=float(np.median(seconds)),
        step_seconds_p90=float(np.percentile(seconds, 90)),
        step_seconds_max=float(seconds.max()),
    )


def write_trajectory(path: str | Path, spec: ModelSpec, result: SimulationResult) -> None:
    """Write the run as CSV: t, states, inputs, outputs (``y_<name>``), references
    (``<name>_ref``), constraint functions (``g_<name>``), solver status and step time; with
    plant effects on, then the measured states (``measured_<state>``) and the inputs the plant
    received (``applied_<input>``)."""
    header = ["t", *spec.states, *spec.inputs, *(f"y_{n}" for n in spec.output_names),
              *(f"{n}_ref" for n in spec.output_names),
              *(f"g_{c.name}" for c in spec.constraints), "status", "step_us"]
    if result.x_measured is not None and result.u_applied is not None:
        header += [*(f"measured_{s}" for s in spec.states), *(f"applied_{u}" for u in spec.inputs)]
    with open(path, "w", newline="", encoding="utf-8") as handle:
        w = csv.writer(handle, lineterminator="\n")
        w.writerow(header)
        for k in range(len(result.t)):
            row = [repr(float(result.t[k])), *(repr(float(v)) for v in result.x[k]),
                   *(repr(float(v)) for v in result.u[k]),
                   *(repr(float(v)) for v in result.y[k]),
                   *(repr(float(v)) for v in result.r[k]),
                   *(repr(float(v)) for v in result.g[k]), result.statuses[k],
                   f"{result.step_seconds[k] * 1e6:.1f}"]
            if result.x_measured is not None and result.u_applied is not None:
                row += [*(repr(float(v)) for v in result.x_measured[k]),
                        *(repr(float(v)) for v in result.u_applied[k])]
            w.writerow(row)
