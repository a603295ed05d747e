"""A sweep's rows as CSV, as the printed summary (quantiles, the worst runs and the command
that replays each alone) and as a histogram PNG."""

from __future__ import annotations

import csv
import math
import shlex
from pathlib import Path
from typing import Any

import numpy as np

from slmpcgen.codegen.output import OutputError
from slmpcgen.errors import escaped
from slmpcgen.tools.sweep import SweepResult
from slmpcgen.tools.sweep.runs import RunRow

QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)
#: Runs listed with their replay command: the worst by the first output's RMSE, and errors.
SHOWN = 3


def header(result: SweepResult) -> list[str]:
    spec = result.spec
    return ["run", "seed", "status", *(v.name for v in result.varies), "steps",
            "failed_steps", *(f"rmse_{y}" for y in spec.output_names),
            *(f"max_error_{y}" for y in spec.output_names),
            *(f"violation_{c.name}" for c in spec.constraints), "message"]


def _number(value: float) -> str:
    return "" if math.isnan(value) else repr(float(value))


def csv_rows(result: SweepResult) -> list[list[str]]:
    """One row per run, in run order: every float as its shortest round trip (``repr``), no
    timing (the CSV of a seed is the same whatever ran it)."""
    out = []
    for r in result.rows:
        out.append([str(r.index), str(r.seed), r.status, *(repr(v) for _, v in r.values),
                    str(r.steps), str(r.failed_steps), *(_number(v) for v in r.rmse),
                    *(_number(v) for v in r.max_error), *(_number(v) for v in r.violation),
                    r.message])
    return out


def write_csv(result: SweepResult, path: str | Path) -> None:
    """Write :func:`csv_rows` under :func:`header` (:class:`OutputError` when it cannot)."""
    try:
        with open(path, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle, lineterminator="\n")
            writer.writerow(header(result))
            writer.writerows(csv_rows(result))
    except OSError as exc:
        raise OutputError(f"{escaped(path)}: cannot write ({exc.strerror})") from None


def replay_command(result: SweepResult, row: RunRow) -> str:
    """The ``slmpcgen simulate`` command that runs ``row`` alone (the same plant, draws and
    seed; its metrics are the row's)."""
    s = result.settings
    args = ["slmpcgen", "simulate", s.model, "--reference", result.reference]
    if s.duration is not None:
        args += ["--duration", repr(s.duration)]
    if s.hold_last:
        args.append("--hold-last")
    args += ["--controller", s.controller]
    for option, chosen in (("--mode", s.mode), ("--backend", s.backend),
                           ("--precision", s.precision)):
        if chosen is not None:
            args += [option, chosen]
    for text in s.mismatch:
        args += ["--mismatch", text]
    for name, value in row.values:
        if name.startswith("x0."):
            args += ["--initial", f"{name.removeprefix('x0.')}={value!r}"]
        else:
            args += ["--mismatch", f"{name}={value!r}"]
    for text in s.noise:
        args += ["--noise", text]
    if s.delay is not None:
        args += ["--delay", str(s.delay)]
    args += ["--seed", str(row.seed)]
    return shlex.join(args)


def _quantile_line(label: str, values: list[float]) -> str:
    if not values:
        return f"{label:<22}" + "".join(f"{'-':>12}" for _ in QUANTILES)
    q = np.quantile(np.array(values), QUANTILES)
    return f"{label:<22}" + "".join(f"{v:>12.4g}" for v in q)


def _values(row: RunRow) -> str:
    return ", ".join(f"{n}={v:.6g}" for n, v in row.values) or "no draws"


def summary(result: SweepResult, allow_failures: bool = False) -> str:
    """What ``sweep`` prints: the setting, the quantiles over the runs that ran to the end, the
    worst runs and the errors, each with its replay command, the time, and a last line that
    says whether the sweep passed."""
    spec, s = result.spec, result.settings
    runs = len(result.rows)
    time = spec.units.time_shown()
    lines = [f"sweep: {spec.name}, {runs} runs of {result.steps} steps "
             f"({result.duration * time.factor:g} {time.unit}), {result.label}, seed {s.seed}",
             f"plant: {'; '.join(result.plant.effects('of each run')) or 'the model'}",
             "varied: " + ("; ".join(_described(v.text) for v in result.varies) or "nothing")]
    done = [r for r in result.rows if r.status != "error"]
    lines += ["", f"status: ok {runs - len(result.failed) - len(result.errors)}, failed "
              f"(steps not solved) {len(result.failed)}, error (the run stopped) "
              f"{len(result.errors)}", "",
              f"{'over ' + str(len(done)) + ' runs':<22}"
              + "".join(f"{_q(q):>12}" for q in QUANTILES)]
    units = spec.units  # the tables' units (display), as simulate's; the CSV keeps the model's
    for j, y in enumerate(spec.output_names):
        shown = units.shown(y)
        lines.append(_quantile_line(f"RMSE {shown.label(y)}",
                                    [r.rmse[j] * shown.factor for r in done]))
    for j, y in enumerate(spec.output_names):
        shown = units.shown(y)
        lines.append(_quantile_line(f"max |error| {shown.label(y)}",
                                    [r.max_error[j] * shown.factor for r in done]))
    for j, c in enumerate(spec.constraints):
        shown = units.shown(c.name)
        lines.append(_quantile_line(f"violation {shown.label(c.name)}",
                                    [r.violation[j] * shown.factor for r in done]))
    lines.append(_quantile_line("failed steps", [float(r.failed_steps) for r in done]))
    first = spec.output_names[0]
    shown = units.shown(first)
    worst = sorted(done, key=lambda r: (-r.rmse[0], r.index))[:SHOWN]
    if worst:
        lines += ["", f"worst runs by RMSE {first} (replay one alone with the command):"]
        for r in worst:
            lines += [f"  run {r.index} (seed {r.seed}, {r.status}): RMSE {first} "
                      f"{r.rmse[0] * shown.factor:.6g}{shown.suffix}; {_values(r)}",
                      f"    {replay_command(result, r)}"]
    if result.errors:
        lines += ["", f"runs that stopped ({len(result.errors)}):"]
        for r in result.errors[:SHOWN]:
            lines += [f"  run {r.index} (seed {r.seed}): {r.message}; {_values(r)}",
                      f"    {replay_command(result, r)}"]
        if len(result.errors) > SHOWN:
            lines.append(f"  ... and {len(result.errors) - SHOWN} more (the CSV lists them)")
    lines += ["", _timing(result), _last_line(result, allow_failures)]
    return "\n".join(lines)


def _described(text: str) -> str:
    return f"{text} (normal)" if "~" in text and "=" not in text else f"{text} (uniform)"


def _q(q: float) -> str:
    return "min" if q == 0.0 else "max" if q == 1.0 else f"p{q * 100:g}"


def _timing(result: SweepResult) -> str:
    """Wall time, and where a run's time went: the controller's steps, building the plant's
    model (with drawn parameters), and the rest (the plant's integration and the loop)."""
    runs = max(1, len(result.rows))
    total, control, building = (sum(r.seconds[i] for r in result.rows) / runs
                                for i in range(3))
    rest = total - control - building
    return (f"time: {result.seconds:.1f} s wall, {result.where}; a run {total:.2f} s: "
            f"controller steps {control:.2f} s, plant model {building:.2f} s, plant "
            f"integration and loop {rest:.2f} s")


def _last_line(result: SweepResult, allow_failures: bool) -> str:
    bad = len(result.failed) + len(result.errors)
    if not bad:
        return f"every run solved every step ({len(result.rows)} runs)"
    what = (f"{len(result.errors)} runs stopped, {len(result.failed)} had steps not solved "
            f"(of {len(result.rows)})")
    return f"{what}; allowed by --allow-failures" if allow_failures else \
        f"FAILED: {what}; exit status 1 (--allow-failures: 0)"


def write_histogram(result: SweepResult, path: str | Path) -> Any:
    """A PNG with one panel per output: the histogram of its RMSE (in its display unit) over
    the runs that ran to the end (Agg, default style, no metadata); returns the panels read
    back."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from slmpcgen.tools.figures import save_figure

    spec = result.spec
    done = [r for r in result.rows if r.status != "error"]
    fig = Figure(figsize=(6.0, 2.4 * spec.ny), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(spec.ny, 1, squeeze=False)[:, 0]
    for j, (ax, y) in enumerate(zip(axes, spec.output_names)):
        shown = spec.units.shown(y)
        values = np.array([r.rmse[j] * shown.factor for r in done])
        if len(values):
            ax.hist(values, bins=min(30, max(5, len(values) // 5)))
        ax.set_title(f"RMSE {y} over {len(done)} runs ({len(result.errors)} stopped)")
        ax.set_xlabel(f"RMSE{shown.suffix}")
        ax.set_ylabel("runs")
    return save_figure(fig, axes, Path(path))
