"""The figure of one closed loop (``slmpcgen simulate --figure``), in the style of
``slmpcgen compare``'s: matplotlib's Agg backend and default style, no metadata, so the same
run gives the same bytes.

Panels, top to bottom: each output with its reference; each input (zero-order hold steps) with
its finite bounds; every constraint's margin to its nearest bound (negative: violated on the
plant); the solver status of every step (0 solved, 1 a stopped solver's iterate applied, 2 the
previous input held after an error).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.model.spec import ModelSpec
from slmpcgen.tools.compare import (
    FIGURE_DPI,
    FIGURE_WIDTH,
    PANEL_HEIGHT,
    FigureData,
    plot_bounds,
    require_matplotlib,
    save_figure,
)
from slmpcgen.tools.simulate import SimulationResult, status_class


def margins(spec: ModelSpec, result: SimulationResult) -> Array:
    """``(n, n_g)``: each constraint's distance to its nearer finite bound at every sample
    (``+inf`` for a side without a bound; negative when the plant violates it)."""
    out = np.full(result.g.shape, np.inf)
    for j, c in enumerate(spec.constraints):
        if c.bound.lower is not None:
            out[:, j] = np.minimum(out[:, j], result.g[:, j] - c.bound.lower)
        if c.bound.upper is not None:
            out[:, j] = np.minimum(out[:, j], c.bound.upper - result.g[:, j])
    return out


def write_simulation_figure(spec: ModelSpec, result: SimulationResult, label: str,
                            path: str | Path) -> FigureData:
    """Write the closed loop's figure as PNG (see the module docstring); ``label`` names the
    controller in the title. Returns the plotted data, read back from the axes."""
    require_matplotlib()
    import matplotlib.style
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = result.t
    n_panels = spec.ny + spec.nu + (1 if spec.constraints else 0) + 1
    target = Path(path)
    with matplotlib.style.context("default"):
        fig = Figure(figsize=(FIGURE_WIDTH, PANEL_HEIGHT * n_panels + 0.6), dpi=FIGURE_DPI,
                     layout="constrained")
        FigureCanvasAgg(fig)
        fig.suptitle(f"{spec.name}: {label}", fontsize="small")
        axes = list(fig.subplots(n_panels, 1, sharex=True, squeeze=False)[:, 0])
        for j, name in enumerate(spec.output_names):
            ax = axes[j]
            ax.plot(t, result.r[:, j], "k--", linewidth=1.0, label="reference")
            ax.plot(t, result.y[:, j], color="C0", linewidth=1.0, label=name)
            ax.set_title(f"output {name}")
            ax.set_ylabel(name)
        for k, name in enumerate(spec.inputs):
            ax = axes[spec.ny + k]
            ax.step(t, result.u[:, k], where="post", color="C1", linewidth=1.0, label=name)
            plot_bounds(ax, t, spec.input_bounds[k])
            ax.set_title(f"input {name}")
            ax.set_ylabel(name)
        if spec.constraints:
            ax = axes[spec.ny + spec.nu]
            margin = margins(spec, result)
            for j, c in enumerate(spec.constraints):
                ax.plot(t, margin[:, j], color=f"C{j % 10}", linewidth=1.0,
                        label=c.name)
            ax.axhline(0.0, color="r", linestyle=":", linewidth=1.0)
            ax.set_title("constraint margins (distance to the nearer bound; < 0 violated)")
            ax.set_ylabel("margin")
        ax = axes[-1]
        ax.step(t, [status_class(s) for s in result.statuses], where="post", color="C2",
                linewidth=1.0, label="status")
        ax.set_yticks([0, 1, 2], ["solved", "iterate", "held"])
        ax.set_title("solver status of each step")
        ax.set_ylabel("status")
        ax.set_xlabel("t [s]")
        for ax in axes:
            ax.grid(True, linewidth=0.3)
            ax.legend(loc="upper right", fontsize="x-small")
        return save_figure(fig, axes, target)
