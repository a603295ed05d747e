"""``slmpcgen sweep``: draws from the seed alone, the same rows on Dask as in this process, a run
that stops reported in its row, the replay command reproducing a row, one-line errors."""

from __future__ import annotations

import csv
import io
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import EXAMPLES, example

from slmpcgen.cli import main
from slmpcgen.errors import BuildError
from slmpcgen.model.plant import PlantSpec
from slmpcgen.tools.simulate import initial_conditions
from slmpcgen.tools.sweep import SweepSettings, run_sweep
from slmpcgen.tools.sweep.draws import draw_runs, parse_vary, run_seeds
from slmpcgen.tools.sweep.payload import ControllerPayload, controller
from slmpcgen.tools.sweep.report import csv_rows, write_histogram

distributed = pytest.importorskip("dask.distributed", reason="dask[distributed] not installed "
                                  "(pip install 'slmpcgen[sweep]')")

#: One xdist worker runs every test that uses the cluster, so it starts once per session.
pytestmark = pytest.mark.xdist_group("dask_cluster")

CARTPOLE = str(EXAMPLES / "cartpole.yaml")
#: x' = a x^2 + u with |u| <= 0.2 from x = 1: held for a < 0.2, a finite escape time beyond
#: (1.1 s for a = 1, 2.4 s for a = 0.5; the reference is 3 s).
BLOWUP = """\
name: blowup
parameters: {a: 0.1}
states: [x]
inputs: [u]
dynamics: {x: a*x*x + u}
outputs: {x: x}
input_bounds: {u: [-0.2, 0.2]}
mpc: {sample_time: 0.05, horizon: 5, output_weights: [1.0], input_rate_weights: [0.1]}
simulation: {initial_state: [1.0], initial_input: [-0.1]}
"""


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A LocalCluster of 2 worker processes (one thread each), as a user's cluster would be."""
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", silence_logs=logging.ERROR) as c:
        yield c


@pytest.fixture(scope="module")
def blowup(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("blowup")
    (folder / "blowup.yaml").write_text(BLOWUP, encoding="utf-8")
    rows = "\n".join(f"{k * 0.05!r},1.0" for k in range(61))
    (folder / "blowup_reference.csv").write_text(f"t,x\n{rows}\n", encoding="utf-8")
    return folder / "blowup.yaml"


def cartpole_sweep(**changes: Any) -> SweepSettings:
    settings = dict(model=CARTPOLE, runs=20, duration=0.3, seed=7,
                    vary=("m_p=-20%:+20%", "x0.theta~0.03", "l=-0.02:0.02"), delay=1,
                    noise=("theta=0.002",))
    settings.update(changes)
    return SweepSettings(**settings)  # type: ignore[arg-type]


def test_a_runs_draws_depend_on_the_seed_and_its_index_only() -> None:
    spec, _ = example("cartpole")
    x0, _ = initial_conditions(spec)
    varies = [parse_vary("m_p=-10%:+10%", spec), parse_vary("x0.theta~0.5", spec)]
    five = draw_runs(5, 3, varies, spec, PlantSpec(), x0)
    assert draw_runs(3, 3, varies, spec, PlantSpec(), x0) == five[:3]
    assert draw_runs(5, 4, varies, spec, PlantSpec(), x0) != five
    # the documented recipe: run i is SeedSequence(S).spawn(N)[i]; its first child draws
    child = np.random.SeedSequence(3).spawn(5)[4]
    rng = np.random.default_rng(child.spawn(2)[0])
    m_p = 0.2 * (1.0 + rng.uniform(-0.1, 0.1))
    theta = 0.0 + rng.normal(0.0, 0.5)
    assert five[4].values == (("m_p", m_p), ("x0.theta", theta))
    assert five[4].seed == run_seeds(3, 4)[1]
    assert 0.18 <= min(d.parameters[0][1] for d in five) <= 0.22


def test_dask_gives_the_rows_of_the_serial_sweep(cluster: Any) -> None:
    serial = run_sweep(cartpole_sweep(workers=0))
    on_dask = run_sweep(cartpole_sweep(scheduler=cluster.scheduler_address))
    assert len(serial.rows) == 20
    assert on_dask.rows == serial.rows  # every field but the timings, exactly
    assert csv_rows(on_dask) == csv_rows(serial)
    assert {r.status for r in serial.rows} == {"ok"}
    # the draws reached the plants: 20 different outcomes
    assert len({r.rmse for r in serial.rows}) == 20
    # a shorter sweep of the same seed is the first rows (a run depends on its index only)
    assert run_sweep(cartpole_sweep(workers=0, runs=3)).rows == serial.rows[:3]


def test_a_run_that_stops_is_reported_in_its_row(cluster: Any, blowup: Path) -> None:
    result = run_sweep(SweepSettings(model=str(blowup), runs=12, seed=1,
                                     vary=("a=-100%:+900%",), controller="reference",
                                     scheduler=cluster.scheduler_address))
    assert [r.index for r in result.rows] == list(range(12))
    a = {r.index: r.values[0][1] for r in result.rows}
    stopped = [r for r in result.rows if r.status == "error"]
    held = [r for r in result.rows if a[r.index] < 0.19]
    assert stopped and held, [(a[r.index], r.status) for r in result.rows]
    for r in stopped:
        assert a[r.index] > 0.2  # only a plant the bounded input cannot hold diverges
        assert "not finite" in r.message or "integration failed" in r.message, r.message
        assert np.isnan(r.rmse[0])
    for r in held:
        assert r.status == "ok" and r.rmse[0] < 0.05


def test_the_cli_writes_the_csv_and_replays_a_run(tmp_path: Path) -> None:
    out, png = tmp_path / "runs.csv", tmp_path / "rmse.png"
    args = ["sweep", CARTPOLE, "--duration", "0.3", "--runs", "4", "--workers", "0",
            "--vary", "m_p=-20%:+20%", "--vary", "x0.theta~0.03", "--delay", "1", "--noise",
            "theta=0.002", "--csv", str(out), "--figure", str(png)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"wrote {out} (4 rows)" in result.stdout and f"wrote {png}" in result.stdout
    rows = list(csv.DictReader(io.StringIO(out.read_text(encoding="utf-8"))))
    assert [r["run"] for r in rows] == ["0", "1", "2", "3"]
    lines = result.stdout.splitlines()
    assert "plant: noise theta 0.002 (seed of each run); delay 1 sample" in lines
    worst = next(i for i, line in enumerate(lines) if line.startswith("  run "))
    index = int(lines[worst].split()[1])
    command = shlex.split(lines[worst + 1])
    assert command[:2] == ["slmpcgen", "simulate"]
    replay = CliRunner().invoke(main, command[1:])
    assert replay.exit_code == 0, replay.output
    table = replay.stdout.splitlines()
    first = table.index(next(line for line in table if line.startswith("output"))) + 1
    rmse = {line.split()[0]: line.split()[-2] for line in table[first:first + 2]}
    units = example("cartpole")[0].units  # the table shows the display units, the CSV the model's
    assert rmse == {y: f"{float(rows[index][f'rmse_{y}']) * units.shown(y).factor:.6g}"
                    for y in ("p", "theta")}
    again = CliRunner().invoke(main, [*args[:-4], "--csv", str(tmp_path / "again.csv")])
    assert again.exit_code == 0
    assert (tmp_path / "again.csv").read_bytes() == out.read_bytes()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_default_local_cluster_writes_the_serial_csv(tmp_path: Path) -> None:
    """``--workers 2`` starts its own LocalCluster: the same CSV as ``--workers 0``."""
    args = ["sweep", CARTPOLE, "--duration", "0.2", "--runs", "3", "--controller", "reference",
            "--vary", "x0.theta~0.05"]
    for workers in ("0", "2"):
        result = CliRunner().invoke(main, [*args, "--workers", workers, "--csv",
                                           str(tmp_path / f"{workers}.csv")])
        assert result.exit_code == 0, result.output
    assert "on a Dask LocalCluster of 2 processes" in result.stdout
    assert (tmp_path / "2.csv").read_bytes() == (tmp_path / "0.csv").read_bytes()


def test_a_stopped_run_makes_the_exit_status_1(blowup: Path, tmp_path: Path) -> None:
    args = ["sweep", str(blowup), "--runs", "3", "--workers", "0", "--controller", "reference",
            "--vary", "a=+900%:+900%"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1
    assert "runs that stopped (3):" in result.stdout
    assert result.stdout.rstrip().endswith("exit status 1 (--allow-failures: 0)")
    allowed = CliRunner().invoke(main, [*args, "--allow-failures"])
    assert allowed.exit_code == 0 and "allowed by --allow-failures" in allowed.stdout


def test_the_histogram_has_a_panel_per_output(tmp_path: Path) -> None:
    result = run_sweep(cartpole_sweep(workers=0, runs=3, controller="reference"))
    figure = write_histogram(result, tmp_path / "h.png")
    assert [p.title for p in figure.panels] == ["RMSE p over 3 runs (0 stopped)",
                                                "RMSE theta over 3 runs (0 stopped)"]


@pytest.mark.parametrize("option, message", [
    (["--vary", "mass=1:2"], "'mass' is neither a parameter of the model nor x0.STATE"),
    (["--vary", "x0.q=1:2"], "'q' is not a state"),
    (["--vary", "m_p=1%:2"], "LOW and HIGH must both be numbers or both percentages"),
    (["--vary", "m_p=2:1"], "LOW is greater than HIGH"),
    (["--vary", "m_p"], "expected NAME=LOW:HIGH (uniform) or NAME~STD (normal)"),
    (["--vary", "m_p~-1"], "standard deviation >= 0"),
    (["--vary", "m_p~1", "--vary", "m_p=0:1"], "m_p is varied twice"),
    (["--scheduler", "tcp://h:1", "--workers", "2"], "--workers and --scheduler exclude"),
])
def test_bad_sweep_options_are_one_line(option: list[str], message: str) -> None:
    result = CliRunner().invoke(main, ["sweep", CARTPOLE, "--runs", "2", "--workers", "0",
                                       *option])
    assert result.exit_code == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert message in result.stderr, result.stderr


def test_without_dask_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import raises ImportError
    result = CliRunner().invoke(main, ["sweep", CARTPOLE, "--runs", "2"])
    assert result.exit_code == 2
    assert result.stderr == ("error: sweep runs on Dask, which is not installed: pip install "
                             "'slmpcgen[sweep]' (or run in this process with --workers 0)\n")


def test_a_payload_for_another_platform_is_refused() -> None:
    payload = ControllerPayload(b"", "x", "extension/x.so", "other-platform cpython-0",
                                "0" * 64)
    with pytest.raises(BuildError, match="compiled for other-platform cpython-0, this worker "
                       "runs"):
        controller(payload)
