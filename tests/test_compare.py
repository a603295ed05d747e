"""``slmpcgen compare``: SLMPC, LTV and the NMPC baseline on the VSA example's 16 s reference.

The orderings of the tracking errors need the whole reference (over its first seconds the robot
rests and every controller tracks to 1e-14), and the NMPC takes 60-100 s of it on a shared
2-core machine, so one module-scoped comparison of the full 16 s serves every assertion on the
numbers, the table and the figure. The numbers are checked against independent computations
(the generated controller's own closed loop, numpy on the trajectories, the PNG's bytes).
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, VSA_COMPARISON_GROUP, example, vsa_comparison

from slmpcgen.cli import main
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.condensed_ltv import LtvReferenceController
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.compare import (
    CompareResult,
    FigureData,
    format_table,
    run_compare,
    to_markdown,
    write_figure,
)
from slmpcgen.tools.simulate import initial_conditions, load_reference, simulate

VSA = "vsa_reaction_wheel"
VSA_YAML = EXAMPLES / f"{VSA}.yaml"
VSA_REF = EXAMPLES / "vsa_reference_16s.csv"
LTV_LABEL = "LTV (generated C)"
SQP_LABEL = "SQP, K = 3 (generated C)"
LABELS = ("SLMPC (generated C)", LTV_LABEL, SQP_LABEL, "NMPC (CasADi + IPOPT)")
#: The panels of the VSA figure (simulate's, one line per controller): the outputs, the inputs,
#: every constraint's margin, the solver status.
CONSTRAINTS = ("dzeta", "dth1", "dth2", "delta1", "delta2")
PANELS = ("output psi", "output dpsi", "input I1", "input I2", "input Iw",
          *(f"constraint {c}: margin to the nearer bound (< 0 violated)" for c in CONSTRAINTS),
          "solver status of each step")

def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


needs_casadi = pytest.mark.skipif(not _has("casadi"), reason="casadi (slmpcgen[nmpc]) missing")
needs_matplotlib = pytest.mark.skipif(not _has("matplotlib"),
                                      reason="matplotlib (slmpcgen[nmpc]) missing")


pytestmark = pytest.mark.xdist_group(VSA_COMPARISON_GROUP)


@pytest.fixture(scope="module")
def full() -> CompareResult:
    """The four controllers on the whole 16 s reference (run once per session: the NMPC takes
    a minute; tests/test_nmpc.py judges the same NMPC closed loop)."""
    if not _has("casadi"):
        pytest.skip("casadi (slmpcgen[nmpc]) missing")
    start = time.perf_counter()
    result: CompareResult = vsa_comparison()
    print(f"\n{format_table(result)}\ncompare (16 s, four controllers) took "
          f"{time.perf_counter() - start:.1f} s")
    return result


def psi_rmse_deg(result: CompareResult, key: str) -> float:
    return float(np.degrees(result.run(key).result.metrics.rmse[0]))


# --- the runs --------------------------------------------------------------------------------


def test_runs_share_the_plant_reference_and_initial_condition(full: CompareResult) -> None:
    spec, _ = example(VSA)
    reference = load_reference(VSA_REF, spec, None)
    x0, _u0 = initial_conditions(spec)
    assert [run.key for run in full.runs] == ["slmpc", "ltv", "sqp3", "nmpc"]
    assert [run.label for run in full.runs] == list(LABELS)
    for run in full.runs:
        r = run.result
        assert len(r.t) == 1601
        assert np.array_equal(r.t, reference.t) and np.array_equal(r.r, reference.values)
        assert np.array_equal(r.x[0], x0)
        assert dict(r.metrics.status_counts) == {"solved": 1601}, (run.label,
                                                                  r.metrics.status_counts)


def test_slmpc_row_is_the_generated_controllers_own_closed_loop(
        full: CompareResult, tmp_path: Path) -> None:
    """The same generated C, built and run here without compare: the same trajectory to the
    bit (the C and the plant integration are deterministic)."""
    spec, model = example(VSA)
    generate(spec, tmp_path / VSA, mode="slmpc")
    controller = GeneratedController(tmp_path / VSA, tmp_path / "build")
    x0, u0 = initial_conditions(spec)
    own = simulate(spec, model, controller, load_reference(VSA_REF, spec, None), x0, u0)
    ours = full.run("slmpc").result
    assert np.array_equal(own.x, ours.x) and np.array_equal(own.u, ours.u)
    assert own.metrics.rmse == ours.metrics.rmse


def test_psi_rmse_orders_ltv_below_slmpc_and_nmpc_below_both(full: CompareResult) -> None:
    """Measured (16 s): NMPC 1.6951 deg < SQP (K = 3) 1.6981 deg < LTV 1.7485 deg <= SLMPC
    1.7508 deg, the SQP within 0.005 deg of the NMPC (issue 15's target). The RMSE is
    recomputed here with numpy from the plant's psi (the state; the output psi is the state)
    against the reference, to 1e-12 relative (summation order only)."""
    spec, _ = example(VSA)
    psi = spec.states.index("psi")
    for run in full.runs:
        r = run.result
        own = np.sqrt(np.mean((r.x[:, psi] - r.r[:, 0]) ** 2))
        assert r.metrics.rmse[0] == pytest.approx(own, rel=1e-12)
        worst = np.abs(r.x[:, psi] - r.r[:, 0]).max()
        assert r.metrics.max_abs_error[0] == pytest.approx(worst, rel=1e-12)
    slmpc, ltv, sqp, nmpc = (psi_rmse_deg(full, k) for k in ("slmpc", "ltv", "sqp3", "nmpc"))
    print(f"\npsi RMSE [deg]: SLMPC {slmpc:.4f}, LTV {ltv:.4f}, SQP {sqp:.4f}, NMPC "
          f"{nmpc:.4f}")
    assert ltv <= slmpc
    assert nmpc < ltv and nmpc < slmpc
    assert sqp < ltv and abs(sqp - nmpc) <= 0.005


def test_generated_slmpc_step_is_50x_faster_than_the_nmpc(full: CompareResult) -> None:
    """Medians of the same run (measured about 40 us for the cffi call against 10-30 ms for
    IPOPT on a shared 2-core machine, i.e. 300-700x); recomputed from the step times."""
    slmpc = full.run("slmpc").result
    nmpc = full.run("nmpc").result
    for r in (slmpc, nmpc):
        assert r.metrics.step_seconds_median == float(np.median(r.step_seconds))
    ratio = nmpc.metrics.step_seconds_median / slmpc.metrics.step_seconds_median
    print(f"\nmedian step: SLMPC {slmpc.metrics.step_seconds_median * 1e6:.1f} us, NMPC "
          f"{nmpc.metrics.step_seconds_median * 1e3:.2f} ms, ratio {ratio:.0f}x")
    assert ratio >= 50.0, ratio


def test_ltv_row_is_the_generated_ltv_controller_and_tracks_its_reference(
        tmp_path: Path) -> None:
    """The LTV row is the generated LTV C's own closed loop, to the bit, and follows its numpy
    reference (:class:`~slmpcgen.formulations.condensed_ltv.LtvReferenceController`, OSQP at eps
    1e-5) closely (2 s,
    where the robot starts to move: the LTV's plan differs from SLMPC's single model there)."""
    result = run_compare(VSA_YAML, VSA_REF, duration=2.0, controllers=("ltv",))
    (run,) = result.runs
    assert (run.key, run.label) == ("ltv", "LTV (generated C)")
    spec, model = example(VSA)
    x0, u0 = initial_conditions(spec)
    reference = load_reference(VSA_REF, spec, 2.0)
    generate(spec, tmp_path / VSA, mode="ltv")
    own = simulate(spec, model, GeneratedController(tmp_path / VSA, tmp_path / "build"),
                   reference, x0, u0)
    assert np.array_equal(own.x, run.result.x) and np.array_equal(own.u, run.result.u)
    assert np.abs(run.result.u - run.result.u[0]).max() > 0.1  # the inputs did move
    numpy_ltv = simulate(spec, model, LtvReferenceController(spec, model=model), reference,
                         x0, u0)
    # OSQP stops at eps 1e-5, the active set is exact: the same tracking to 1e-3 deg
    gap = np.degrees(abs(numpy_ltv.metrics.rmse[0] - run.result.metrics.rmse[0]))
    assert gap <= 1e-3, gap


# --- the tables ------------------------------------------------------------------------------


def expected_row(full: CompareResult, key: str) -> dict[str, float]:
    """The numbers a row must show, taken from the run's metrics (headers from the spec)."""
    spec, _ = example(VSA)
    m = full.run(key).result.metrics
    row: dict[str, float] = {}
    for j, name in enumerate(spec.output_names):  # the model file displays them in degrees
        unit = {"psi": "deg", "dpsi": "deg/s"}[name]
        row[f"{name} RMSE [{unit}]"] = np.degrees(m.rmse[j])
        row[f"{name} max \\|error\\| [{unit}]"] = np.degrees(m.max_abs_error[j])
    for c, v in zip(spec.constraints, m.max_violation):
        row[f"{c.name} max violation [{spec.units.unit(c.name)}]"] = v
    for name, v in zip(spec.inputs, m.max_input_violation):
        row[f"{name} (input) max violation [A]"] = v
    row["not solved"] = float(m.failures)
    row["step median [us]"] = m.step_seconds_median * 1e6
    row["step p90 [us]"] = m.step_seconds_p90 * 1e6
    row["step max [us]"] = m.step_seconds_max * 1e6
    run = full.run(key)  # the C's feedback calls; the NMPC's latency is its whole step
    latency = run.result.step_seconds if key == "nmpc" else run.feedback_seconds
    row["feedback median [us]"] = float(np.median(latency)) * 1e6
    return row


def test_feedback_latency_is_part_of_each_c_step(full: CompareResult) -> None:
    """Every generated-C row timed one feedback per step, each shorter than the step that
    holds it (prepare + feedback); the NMPC's latency is its whole step."""
    for run in full.runs:
        steps = run.result.step_seconds
        if run.key == "nmpc":
            assert run.feedback_seconds == ()
            assert run.feedback_median == float(np.median(steps))
            continue
        feedback = np.asarray(run.feedback_seconds)
        assert feedback.shape == steps.shape and np.all(feedback < steps), run.key


def close_to_printed(text: str, value: float, header: str) -> bool:
    """Whether a printed cell is ``value`` to its printed digits: errors have 6 significant
    digits (half a unit: 5e-6 relative), violations 3 (5e-3), times one decimal of us."""
    printed = float(text)
    if header.endswith("[us]"):
        return abs(printed - value) <= 0.05 + 1e-9
    if "violation" in header:
        return printed == value == 0.0 or abs(printed - value) <= 5e-3 * abs(value)
    if header == "not solved":
        return printed == value
    return abs(printed - value) <= 5e-6 * abs(value)


def test_markdown_has_one_row_per_controller_with_the_runs_numbers(full: CompareResult) -> None:
    text = to_markdown(full)
    rows = [line for line in text.splitlines() if line.startswith("|")]
    cells = [re.split(r"(?<!\\)\|", line)[1:-1] for line in rows]
    header = [c.strip() for c in cells[0]]
    assert header[0] == "controller"
    assert set(cells[1]) <= {"---", "---:"}
    body = cells[2:]
    assert [c[0].strip() for c in body] == list(LABELS)
    for key, row in zip(("slmpc", "ltv", "sqp3", "nmpc"), body):
        expected = expected_row(full, key)
        assert header[1:] == list(expected), header
        for name, cell in zip(header[1:], row[1:]):
            assert close_to_printed(cell.strip(), expected[name], name), (key, name, cell)


def test_plain_table_shows_the_markdown_numbers(full: CompareResult) -> None:
    """Each plain-text row (a number) holds the Markdown column's cells, controller by
    controller."""
    markdown = [re.split(r"(?<!\\)\|", line)[1:-1]
                for line in to_markdown(full).splitlines() if line.startswith("|")]
    header = [c.strip().replace("\\|", "|") for c in markdown[0]]
    plain = format_table(full).splitlines()
    for i, name in enumerate(header[1:], start=1):
        line = next(line for line in plain if line.startswith(name + " "))
        assert line[len(name):].split() == [row[i].strip() for row in markdown[2:]], name
    assert any(line.startswith("median step: SLMPC (generated C)") and "NMPC" in line
               for line in plain)


# --- the figure ------------------------------------------------------------------------------


def png_chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    """The chunks of a PNG file (type, payload), each CRC checked."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    chunks, pos = [], 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, payload = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert zlib.crc32(kind + payload) == crc
        chunks.append((kind, payload))
        pos += 12 + length
    return chunks


@needs_matplotlib
def test_figure_has_the_panels_and_plots_the_tables_run(full: CompareResult,
                                                         tmp_path: Path) -> None:
    spec, _ = example(VSA)
    path = tmp_path / "compare.png"
    figure = write_figure(full, path)
    assert isinstance(figure, FigureData) and figure.path == path
    data = path.read_bytes()
    chunks = png_chunks(data)
    width, height = struct.unpack(">II", chunks[0][1][:8])
    assert (width, height) == (800, round((2.0 * len(PANELS) + 0.6) * 100))
    # no text, time or version chunks: the bytes depend on the plotted data only
    assert {kind for kind, _ in chunks} <= {b"IHDR", b"IDAT", b"IEND", b"pHYs"}
    assert tuple(p.title for p in figure.panels) == PANELS
    assert tuple(p.ylabel for p in figure.panels) == (
        "psi [deg]", "dpsi [deg/s]", "I1 [A]", "I2 [A]", "Iw [A]",
        *(f"{c} margin [{'m' if c.startswith('delta') else 'rad/s'}]" for c in CONSTRAINTS),
        "status")
    t = full.runs[0].result.t
    for j, panel in enumerate(figure.panels[:2]):  # shown in degrees (the model's display)
        reference, *lines = panel.lines
        assert reference.label == "reference"
        assert np.array_equal(reference.x, t)
        np.testing.assert_allclose(reference.y, np.degrees(full.runs[0].result.r[:, j]),
                                   rtol=1e-15)
        assert [line.label for line in lines] == list(LABELS)
        for line, run in zip(lines, full.runs):
            assert np.array_equal(line.x, run.result.t)
            np.testing.assert_allclose(line.y, np.degrees(run.result.y[:, j]), rtol=1e-15)
    limits = {"I1": 3.1, "I2": 3.1, "Iw": 1.2}
    for k, (panel, name) in enumerate(zip(figure.panels[2:5], limits)):
        *lines, low, high = panel.lines
        assert [line.label for line in lines] == list(LABELS)
        for line, run in zip(lines, full.runs):
            assert np.array_equal(line.x, run.result.t)
            assert np.array_equal(line.y, run.result.u[:, k])
        assert (low.label, high.label) == ("lower bound", "upper bound")
        assert np.array_equal(low.y, [-limits[name]] * 2)
        assert np.array_equal(high.y, [limits[name]] * 2)
        assert np.array_equal(low.x, [0.0, 16.0])
    bounds = {"dzeta": 260.0, "dth1": 5.0, "dth2": 5.0}
    for panel, name in zip(figure.panels[5:8], bounds):
        *lines, zero = panel.lines
        assert [line.label for line in lines] == list(LABELS) and zero.label == "bound"
        for line, run in zip(lines, full.runs):
            state = run.result.x[:, spec.states.index(name)]
            np.testing.assert_allclose(line.y, bounds[name] - np.abs(state), rtol=0,
                                       atol=1e-12)
    status = figure.panels[-1].lines
    assert [line.label for line in status] == list(LABELS)
    for line, run in zip(status, full.runs):
        assert list(line.y) == [0] * len(run.result.t)  # every step of every run solved
    # the psi panel is what the table measures: its RMSE from the plotted lines (in degrees)
    psi_ref, *psi_lines = figure.panels[0].lines
    for line, run in zip(psi_lines, full.runs):
        assert np.sqrt(np.mean((line.y - psi_ref.y) ** 2)) == pytest.approx(
            np.degrees(run.result.metrics.rmse[0]), rel=1e-12)
    # the same run gives the same bytes (rendered twice in one process from the same arrays,
    # so the same on any CPU; the PNG carries no timestamp)
    assert write_figure(full, tmp_path / "again.png").path.read_bytes() == data


# --- the command line ------------------------------------------------------------------------


@needs_casadi
@needs_matplotlib
def test_cli_prints_the_table_and_writes_markdown_and_figure(tmp_path: Path) -> None:
    figure, markdown = tmp_path / "fig.png", tmp_path / "table.md"
    result = CliRunner().invoke(main, ["compare", str(VSA_YAML), "--reference", str(VSA_REF),
                                       "--duration", "0.2", "--figure", str(figure),
                                       "--markdown", str(markdown)])
    assert result.exit_code == 0, result.output
    assert "vsa_reaction_wheel, 21 steps (0.2 s)" in result.output
    assert all(label in result.output for label in LABELS)
    assert f"wrote {markdown}" in result.output and f"wrote {figure}" in result.output
    rows = [line for line in markdown.read_text().splitlines() if line.startswith("| ")]
    assert [row.split("|")[1].strip() for row in rows[1:]] == list(LABELS)
    png_chunks(figure.read_bytes())


@needs_matplotlib
def test_figure_bytes_are_the_same_in_two_processes(tmp_path: Path) -> None:
    """Two separate ``compare --no-nmpc`` runs: the step times differ, the trajectories (and so
    the figure) do not."""
    outputs = []
    for name in ("one.png", "two.png"):
        out = tmp_path / name
        done = subprocess.run([sys.executable, "-m", "slmpcgen.cli", "compare", str(VSA_YAML),
                               "--reference", str(VSA_REF), "--duration", "3",
                               "--no-nmpc", "--figure", str(out)],
                              capture_output=True, text=True, check=False)
        assert done.returncode == 0, done.stderr
        assert "NMPC" not in done.stdout
        outputs.append(out.read_bytes())
    assert outputs[0] == outputs[1]


def test_bad_model_is_one_line_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nstates: [a]\n")
    result = CliRunner().invoke(main, ["compare", str(bad), "--reference", str(VSA_REF),
                                       "--no-nmpc"])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {bad}: ") and result.stderr.count("\n") == 1
    assert result.stdout == ""


def test_bad_reference_and_missing_output_folder_are_one_line_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "ref.csv"
    bad.write_text("t,psi_ref\n0,1\n0.01,2\n")
    result = CliRunner().invoke(main, ["compare", str(VSA_YAML), "--reference", str(bad),
                                       "--no-nmpc"])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert result.stderr.startswith(f"error: {bad}: no column 'dpsi' or 'dpsi_ref'")
    nowhere = tmp_path / "missing" / "table.md"
    start = time.perf_counter()
    result = CliRunner().invoke(main, ["compare", str(VSA_YAML), "--reference", str(VSA_REF),
                                       "--no-nmpc", "--markdown", str(nowhere)])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert result.stderr == f"error: {nowhere}: the folder {nowhere.parent} does not exist\n"
    assert time.perf_counter() - start < 5.0  # before any closed loop (16 s of them)


def test_missing_casadi_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes ``import casadi`` fail
    start = time.perf_counter()
    result = CliRunner().invoke(main, ["compare", str(VSA_YAML), "--reference", str(VSA_REF)])
    assert result.exit_code == 2
    assert result.stderr == ("error: the NMPC baseline needs CasADi, which is not installed: "
                             "pip install 'slmpcgen[nmpc]' (or leave the baseline out: "
                             "--no-nmpc)\n")
    assert result.stdout == ""
    assert time.perf_counter() - start < 5.0  # before the SLMPC and LTV closed loops


def test_missing_matplotlib_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    result = CliRunner().invoke(main, ["compare", str(VSA_YAML), "--reference", str(VSA_REF),
                                       "--no-nmpc", "--figure", str(tmp_path / "f.png")])
    assert result.exit_code == 2
    assert result.stderr == ("error: the figure needs matplotlib, which is not installed: "
                             "pip install 'slmpcgen[nmpc]'\n")
    assert not (tmp_path / "f.png").exists()


def test_unknown_controller_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="controllers must be distinct names"):
        run_compare(VSA_YAML, VSA_REF, controllers=("slmpc", "mpc"))
