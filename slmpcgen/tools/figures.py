"""The figures of closed loops: ``slmpcgen simulate --figure`` (one run) and ``slmpcgen compare
--figure`` (one line per controller), drawn by one function in one style: matplotlib's Agg
backend and default style, no metadata, so the same runs give the same bytes.

Panels, top to bottom: each output with its reference; each input (zero-order hold steps) with
its finite bounds; each constraint's margin to its nearer bound (negative: violated on the
plant); the solver status of every step (0 solved, 1 a stopped solver's iterate applied, 2 the
previous input held after an error). Values are shown in the model's ``display`` units when the
model file gives them (slmpcgen/model/units.py), else in its ``units``.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.codegen.output import OutputError
from slmpcgen.errors import SlmpcgenError
from slmpcgen.model.spec import Bound, ModelSpec
from slmpcgen.tools.simulate import SimulationResult, status_class

#: Figure size: width, and height per panel [in]; resolution [dpi].
FIGURE_WIDTH, PANEL_HEIGHT, FIGURE_DPI = 8.0, 2.0, 100
INSTALL_HINT = "pip install 'slmpcgen[nmpc]'"
STATUS_TICKS = ("solved", "iterate", "held")


class FigureUnavailableError(SlmpcgenError):
    """matplotlib (the figure's optional dependency) is not installed."""


@dataclass(frozen=True)
class PlottedLine:
    """One line of a panel as the figure holds it."""

    label: str
    x: Array
    y: Array


@dataclass(frozen=True)
class Panel:
    """One panel (axes) of the figure."""

    title: str
    ylabel: str
    lines: tuple[PlottedLine, ...]


@dataclass(frozen=True)
class FigureData:
    """What a figure function wrote: the file and the panels read back from its axes."""

    path: Path
    panels: tuple[Panel, ...]


def require_matplotlib() -> None:
    """Raise :class:`FigureUnavailableError` (one line, with the install command) when
    matplotlib is missing; called before the closed loops so a figure request fails fast."""
    try:
        importlib.import_module("matplotlib")
    except ImportError:
        raise FigureUnavailableError(
            f"the figure needs matplotlib, which is not installed: {INSTALL_HINT}") from None


def check_output(path: str | Path) -> None:
    """:class:`OutputError` unless ``path``'s folder exists (checked before the closed loops,
    so that a typo does not cost the minutes of an NMPC run)."""
    folder = Path(path).parent
    if not folder.is_dir():
        raise OutputError(f"{path}: the folder {folder} does not exist")


def margins(spec: ModelSpec, result: SimulationResult) -> Array:
    """``(n, n_g)``: each constraint's distance to its nearer finite bound at every sample
    (``+inf`` for a side without a bound; negative when the plant violates it), in the
    model's units."""
    out = np.full(result.g.shape, np.inf)
    for j, c in enumerate(spec.constraints):
        if c.bound.lower is not None:
            out[:, j] = np.minimum(out[:, j], result.g[:, j] - c.bound.lower)
        if c.bound.upper is not None:
            out[:, j] = np.minimum(out[:, j], c.bound.upper - result.g[:, j])
    return out


def plot_bounds(ax: Any, t: Array, bound: Bound, factor: float = 1.0) -> None:
    """The finite sides of ``bound`` (times ``factor``) as dotted red lines across ``t``
    (labelled for the legend and for :class:`FigureData`)."""
    for side, value in (("lower", bound.lower), ("upper", bound.upper)):
        if value is not None:
            ax.plot([t[0], t[-1]], [value * factor, value * factor], color="r",
                    linestyle=":", linewidth=1.0, label=f"{side} bound")


def save_figure(fig: Any, axes: Iterable[Any], target: Path) -> FigureData:
    """Write ``fig`` as PNG (no metadata: the same data gives the same bytes) and read its
    panels back from ``axes`` (matplotlib's Figure and Axes)."""
    try:
        fig.savefig(target, format="png", metadata={"Software": None})
    except OSError as exc:
        raise OutputError(f"{target}: cannot write the figure ({exc.strerror})") from None
    panels = tuple(
        Panel(title=ax.get_title(), ylabel=ax.get_ylabel(), lines=tuple(
            PlottedLine(label=str(line.get_label()),
                        x=np.asarray(line.get_xdata(), dtype=float),
                        y=np.asarray(line.get_ydata(), dtype=float))
            for line in ax.get_lines()))
        for ax in axes)
    return FigureData(path=target, panels=panels)


def write_closed_loops_figure(spec: ModelSpec, runs: Sequence[tuple[str, SimulationResult]],
                              title: str, path: str | Path) -> FigureData:
    """Write the figure of one or more closed loops on the same reference as PNG (see the
    module docstring): one line per run (``(label, result)``) in every panel, the reference
    of the first run. Returns the plotted data, read back from the axes."""
    require_matplotlib()
    import matplotlib.style
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    units = spec.units
    clock = units.time_shown()
    first = runs[0][1]
    t = first.t * clock.factor
    n_panels = spec.ny + spec.nu + len(spec.constraints) + 1
    target = Path(path)
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(FIGURE_WIDTH, PANEL_HEIGHT * n_panels + 0.6), dpi=FIGURE_DPI,
                     layout="constrained")
        FigureCanvasAgg(fig)
        fig.suptitle(f"{spec.name}: {title}", fontsize="small")
        axes = list(fig.subplots(n_panels, 1, sharex=True, squeeze=False)[:, 0])
        for j, name in enumerate(spec.output_names):
            ax, shown = axes[j], units.shown(name)
            ax.plot(t, first.r[:, j] * shown.factor, "k--", linewidth=1.0, label="reference")
            for i, (label, run) in enumerate(runs):
                ax.plot(run.t * clock.factor, run.y[:, j] * shown.factor, color=f"C{i}",
                        linewidth=1.0, label=label)
            ax.set_title(f"output {name}")
            ax.set_ylabel(shown.label(name))
        for k, name in enumerate(spec.inputs):
            ax, shown = axes[spec.ny + k], units.shown(name)
            for i, (label, run) in enumerate(runs):
                ax.step(run.t * clock.factor, run.u[:, k] * shown.factor, where="post",
                        color=f"C{i}", linewidth=1.0, label=label)
            plot_bounds(ax, t, spec.input_bounds[k], shown.factor)
            ax.set_title(f"input {name}")
            ax.set_ylabel(shown.label(name))
        for j, c in enumerate(spec.constraints):
            ax, shown = axes[spec.ny + spec.nu + j], units.shown(c.name)
            for i, (label, run) in enumerate(runs):
                ax.plot(run.t * clock.factor, margins(spec, run)[:, j] * shown.factor,
                        color=f"C{i}", linewidth=1.0, label=label)
            ax.axhline(0.0, color="r", linestyle=":", linewidth=1.0, label="bound")
            ax.set_title(f"constraint {c.name}: margin to the nearer bound (< 0 violated)")
            ax.set_ylabel(shown.label(f"{c.name} margin"))
        ax = axes[-1]
        for i, (label, run) in enumerate(runs):
            ax.step(run.t * clock.factor, [status_class(s) for s in run.statuses],
                    where="post", color=f"C{i}", linewidth=1.0, label=label)
        ax.set_yticks([0, 1, 2], list(STATUS_TICKS))
        ax.set_title("solver status of each step")
        ax.set_ylabel("status")
        ax.set_xlabel(clock.label("t"))
        for ax in axes:
            ax.grid(True, linewidth=0.3)
            ax.legend(loc="upper right", fontsize="x-small")
        return save_figure(fig, axes, target)


def write_simulation_figure(spec: ModelSpec, result: SimulationResult, label: str,
                            path: str | Path) -> FigureData:
    """``simulate --figure``: the figure of one closed loop; ``label`` names the controller."""
    return write_closed_loops_figure(spec, [(label, result)], label, path)
