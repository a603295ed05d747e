"""Hostile inputs through the command line (issue 18): each is answered by one line on stderr,
``error: ...``, exit status 2 and no traceback.

The classes: YAML tags of every kind and the YAML 1.1 forms a YAML 1.2 reader would read
otherwise; a huge CSV field, control characters and ANSI escapes in CSV headers and in paths (a
newline in a path); durations and time columns that would ask for billions of samples; negative,
zero, nan and infinite options; ``/dev/zero``, a FIFO and a file whose ``stat`` size lies, as
the model file and as the reference; the ``-o`` cases (a link, a file, a read-only ``osqp/``).

The cases that could eat memory or hang run in a subprocess under ``RLIMIT_AS`` of 2 GiB and a
timeout, so a regression fails instead of taking the machine with it.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from test_malformed import VALID

from slmpcgen.cli import main
from slmpcgen.codegen import output
from slmpcgen.codegen.emit import generate
from slmpcgen.model.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
MEMORY_LIMIT = 2 << 30
TIMEOUT_S = 60
#: A reference of the double integrator VALID (output x, sample time 0.1 s).
REFERENCE = "t,x_ref\n0,0\n1,1\n"


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_runner(args: list[str]) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        result.exception
    return result.exit_code, result.stdout, result.stderr


def assert_one_error_line(answer: tuple[int, str, str], *needles: str) -> str:
    """Exit 2, nothing on stdout, one printable line ``error: ...`` holding every needle."""
    code, out, err = answer
    assert "Traceback" not in err and "Traceback" not in out, err
    assert code == 2, (code, err)
    assert out == ""
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    line = err[:-1]
    assert line.startswith("error: "), line
    assert line.isprintable(), repr(line)  # no raw control character, no ANSI escape
    for needle in needles:
        assert needle in line, (needle, line)
    return line


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """A folder with the valid model ``dint.yaml`` and its reference ``ref.csv``."""
    (tmp_path / "dint.yaml").write_text(VALID)
    (tmp_path / "ref.csv").write_text(REFERENCE)
    return tmp_path


# --------------------------------------------------------------------------- YAML tags

def _model(old: str, new: str) -> str:
    assert VALID.count(old) == 1, old
    return VALID.replace(old, new)


TAGGED = {
    # explicit core tags on text that is not of their YAML 1.2 form
    "int_hex_digit": ("  m: 2.0\n", "  m: !!int 0x1g\n", "parameters.m",
                      "'0x1g' is not a YAML 1.2 !!int"),
    "int_fraction": ("  m: 2.0\n", "  m: !!int 1.5\n", "parameters.m",
                     "'1.5' is not a YAML 1.2 !!int"),
    "int_binary": ("horizon: 10", "horizon: !!int 0b1010", "mpc.horizon",
                   "'0b1010' is not a YAML 1.2 !!int"),
    "float_text": ("  m: 2.0\n", "  m: !!float abc\n", "parameters.m",
                   "'abc' is not a YAML 1.2 !!float"),
    "float_base60": ("sample_time: 0.1", "sample_time: !!float '0:30'", "mpc.sample_time",
                     "'0:30' is not a YAML 1.2 !!float"),
    "float_underscore": ("sample_time: 0.1", "sample_time: !!float 0_.1", "mpc.sample_time",
                         "is not a YAML 1.2 !!float"),
    "bool_maybe": ("  m: 2.0\n", "  m: !!bool maybe\n", "parameters.m",
                   "'maybe' is not a YAML 1.2 !!bool"),
    "bool_yes": ("  m: 2.0\n", "  m: !!bool yes\n", "parameters.m",
                 "'yes' is not a YAML 1.2 !!bool"),
    "null_text": ("  m: 2.0\n", "  m: !!null x\n", "parameters.m",
                  "'x' is not a YAML 1.2 !!null"),
    "str_on_list": ("states: [x, v]", "states: !!str [x, v]", "states",
                    "the tag '!!str' belongs on a single value, not on a list"),
    "seq_on_value": ("  m: 2.0\n", "  m: !!seq 2.0\n", "parameters.m",
                     "the tag '!!seq' belongs on a list"),
    "int_octal_1_1": ("horizon: 10", "horizon: !!int 012", "mpc.horizon",
                      "'012' is 10 in YAML 1.1 but 12 in YAML 1.2"),
    # tags that are not plain data
    "timestamp": ("  m: 2.0\n", "  m: !!timestamp x\n", "parameters.m",
                  "the tag '!!timestamp' is not allowed"),
    "binary": ("  m: 2.0\n", "  m: !!binary MC4x\n", "parameters.m",
               "the tag '!!binary' is not allowed"),
    "set": ("definitions:\n", "definitions: !!set\n", "definitions",
            "the tag '!!set' is not allowed"),
    "omap": ("outputs:\n  x: x\n", "outputs: !!omap\n  - x: x\n", "outputs",
             "the tag '!!omap' is not allowed"),
    "pairs": ("outputs:\n  x: x\n", "outputs: !!pairs\n  - x: x\n", "outputs",
              "the tag '!!pairs' is not allowed"),
    "merge": ("  m: 2.0\n", "  m: !!merge 2.0\n", "parameters.m",
              "the tag '!!merge' is not allowed"),
    "python_tuple": ("states: [x, v]", "states: !!python/tuple [x, v]", "states",
                     "the tag '!!python/tuple' is not allowed"),
    "python_apply": ("  v: f - c*v\n", "  v: !!python/object/apply:os.getcwd []\n",
                     "dynamics.v", "the tag '!!python/object/apply:os.getcwd' is not allowed"),
    "python_name": ("  c: 0.1\n", "  c: !!python/name:os.system\n", "parameters.c",
                    "the tag '!!python/name:os.system' is not allowed"),
    "local": ("  v: f - c*v\n", "  v: !expr f - c*v\n", "dynamics.v",
              "the tag '!expr' is not allowed"),
    "verbatim": ("  m: 2.0\n", "  m: !<tag:example.com,2000:num> 2.0\n", "parameters.m",
                 "the tag 'tag:example.com,2000:num' is not allowed"),
    "control_character_tag": ("  m: 2.0\n", "  m: !<!%1B[31m> 2.0\n", "parameters.m",
                              "the tag '!\\x1b[31m' is not allowed"),
    # YAML 1.1 forms: a boolean or number in 1.1, text or another number in 1.2
    "yes_item": ("states: [x, v]", "states: [x, yes]", "states[1]",
                 "'yes' is a boolean in YAML 1.1 but text in YAML 1.2: quote it"),
    "on_key": ("  m: 2.0\n", "  m: 2.0\n  on: 1.0\n", "parameters",
               "key 'on' is a boolean in YAML 1.1"),
    "No_key": ("  c: 0.1\n", "  No: 0.1\n", "parameters", "key 'No' is a boolean in YAML 1.1"),
    "leading_zero": ("horizon: 10", "horizon: 010", "mpc.horizon",
                     "'010' is 8 in YAML 1.1 but 10 in YAML 1.2"),
    "binary_int": ("max_iter: 100", "max_iter: 0b1100100", "solver.max_iter",
                   "'0b1100100' is a number in YAML 1.1 but text in YAML 1.2"),
    "underscore_int": ("max_iter: 100", "max_iter: 1_00", "solver.max_iter",
                       "'1_00' is a number in YAML 1.1 but text"),
    "underscore_float": ("sample_time: 0.1", "sample_time: 0.1_0", "mpc.sample_time",
                         "'0.1_0' is a number in YAML 1.1 but text"),
    "base60_int": ("horizon: 10", "horizon: 1:10", "mpc.horizon",
                   "'1:10' is a number in YAML 1.1 but text"),
    "base60_float": ("sample_time: 0.1", "sample_time: 0:0.1", "mpc.sample_time",
                     "'0:0.1' is a number in YAML 1.1 but text"),
    "signed_hex": ("  c: 0.1\n", "  c: -0x1\n", "parameters.c",
                   "'-0x1' is a number in YAML 1.1 but text"),
}


@pytest.mark.parametrize("case", sorted(TAGGED))
def test_tagged_and_yaml11_scalars_are_one_line(tmp_path: Path, case: str) -> None:
    old, new, key, reason = TAGGED[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(_model(old, new))
    line = assert_one_error_line(run_runner(["check", str(path)]), reason)
    assert line.startswith(f"error: {path}: {key}: " if key else f"error: {path}: ")


def test_off_is_refused_where_a_name_is_expected(tmp_path: Path) -> None:
    path = tmp_path / "off.yaml"
    path.write_text(_model("inputs: [f]", "inputs: [OFF]"))
    assert_one_error_line(run_runner(["check", str(path)]),
                          "inputs[0]: line 8: 'OFF' is a boolean in YAML 1.1")


def test_redefined_tag_handle_is_not_a_core_tag(tmp_path: Path) -> None:
    path = tmp_path / "handle.yaml"
    path.write_text("%TAG !! tag:example.com,2000:\n---\n" + _model("  m: 2.0\n",
                                                                     "  m: !!float 2.0\n"))
    assert_one_error_line(run_runner(["check", str(path)]),
                          "parameters.m: line 6: the tag 'tag:example.com,2000:float'")


@pytest.mark.parametrize(("old", "new", "shown"), [
    ("horizon: 10", "horizon: !!int 0x0a", "horizon       10"),
    ("horizon: 10", "horizon: 0o12", "horizon       10"),
    ("horizon: 10", "horizon: 0x0A", "horizon       10"),
    ("horizon: 10", "horizon: !!int '10'", "horizon       10"),
    ("sample_time: 0.1", "sample_time: 1e-1", "steps of 0.1 s"),
    ("sample_time: 0.1", "sample_time: !!float 1e-1", "steps of 0.1 s"),
    ("sample_time: 0.1", "sample_time: !<tag:yaml.org,2002:float> .1", "steps of 0.1 s"),
    ("description: Double", "description: ! 2001-12-14 Double", "(ok)"),
    ("description: Double", "description: 2001-12-14 Double", "(ok)"),
])
def test_yaml12_forms_are_read(tmp_path: Path, old: str, new: str, shown: str) -> None:
    path = tmp_path / "ok.yaml"
    path.write_text(_model(old, new))
    code, out, err = run_runner(["check", str(path)])
    assert (code, err) == (0, "")
    assert shown in out


# --------------------------------------------------------------------------- user text

@pytest.mark.parametrize(("header", "shown"), [
    ("t,\x1b[31mred\x1b[0m", "(columns: t, \\x1b[31mred\\x1b[0m)"),
    ('t,"line\nbreak"', "(columns: t, line\\nbreak)"),
    ("t,\u202ex_ref", "(columns: t, \\u202ex_ref)"),
    ("t," + "w" * 5000, "(columns: t, www"),
    (",".join(f"c{i}" for i in range(5000)), "c19, ... (5000 columns)"),
])
def test_reference_headers_are_escaped(work: Path, header: str, shown: str) -> None:
    (work / "bad.csv").write_text(f"{header}\n0,1\n", newline="")
    line = assert_one_error_line(run_runner(["simulate", str(work / "dint.yaml"),
                                             "--reference", str(work / "bad.csv")]), shown)
    assert len(line) < 2100


@pytest.mark.parametrize(("body", "reason"), [
    ("t,x_ref\n0," + "1" * 200_000 + "\n", "line 2: not a CSV row (field larger than field limit"),
    ("t,x_ref\n0,1\x00\n", "line 2: column 'x_ref': '1\\x00' is not a number"),
    ("t,x_ref\n0,\x1b[2J\n", "line 2: column 'x_ref': '\\x1b[2J' is not a number"),
    ("t,x_ref\n0\n", "line 2: no value in column 'x_ref' (the row has 1 fields)"),
    ("t,x_ref\n0,1e999\n", "non-finite value"),
    ("", "expected a header and at least one row"),
    ("t,x_ref\n", "expected a header and at least one row"),
])
def test_reference_fields(work: Path, body: str, reason: str) -> None:
    (work / "bad.csv").write_text(body, newline="")
    assert_one_error_line(run_runner(["simulate", str(work / "dint.yaml"), "--reference",
                                      str(work / "bad.csv")]), f"bad.csv: {reason}")


def test_duration_beyond_the_reference_needs_hold_last(work: Path) -> None:
    """ref.csv ends at 1 s: --duration 2 was silently the last row held for 1 s; now it is one
    line naming both times, and --hold-last asks for the hold explicitly."""
    args = ["simulate", str(work / "dint.yaml"), "--reference", str(work / "ref.csv"),
            "--duration", "2"]
    assert_one_error_line(run_runner(args), "ref.csv: --duration 2 s is beyond the "
                          "reference's last time 1 s: shorten it, or hold the last row with "
                          "--hold-last")
    code, out, err = run_runner([*args, "--hold-last"])
    assert (code, err) == (0, ""), err
    assert "21 steps (2 s)" in out
    code, out, err = run_runner([*args[:-1], "1"])  # up to the last time: no flag needed
    assert (code, err) == (0, ""), err


def test_reference_with_a_byte_order_mark_and_cr_lines_is_read(work: Path) -> None:
    (work / "bom.csv").write_bytes(b"\xef\xbb\xbft,x_ref\r0,0\r1,1\r")
    code, out, err = run_runner(["simulate", str(work / "dint.yaml"), "--reference",
                                 str(work / "bom.csv"), "--duration", "0.2"])
    assert (code, err) == (0, ""), err
    assert "3 steps (0.2 s)" in out


@pytest.mark.parametrize("name", ["new\nline", "esc\x1b[31mape", "tab\there", "bell\x07"])
def test_control_characters_in_paths(work: Path, name: str) -> None:
    shown = name.encode("unicode_escape").decode("ascii")
    # a model file of that name with a defect, and one that does not exist
    (work / f"{name}.yaml").write_text(_model("horizon: 10", "horizon: 0"))
    assert_one_error_line(run_runner(["check", str(work / f"{name}.yaml")]),
                          f"{shown}.yaml: mpc.horizon: ")
    assert_one_error_line(run_runner(["check", str(work / f"{name}-missing.yaml")]),
                          f"{shown}-missing.yaml: cannot read file")
    # a reference of that name with a defect, and one that does not exist
    (work / f"{name}.csv").write_text("t\n0\n")
    assert_one_error_line(run_runner(["simulate", str(work / "dint.yaml"), "--reference",
                                      str(work / f"{name}.csv")]), f"{shown}.csv: no column")
    assert_one_error_line(run_runner(["simulate", str(work / "dint.yaml"), "--reference",
                                      str(work / f"{name}-missing.csv")]),
                          f"{shown}-missing.csv: cannot read file")


def test_a_long_path_is_cut(work: Path) -> None:
    deep = work / ("d" * 200) / ("e" * 200)
    line = assert_one_error_line(run_runner(["check", str(deep / "m.yaml")]),
                                 "...", "eeee/m.yaml: cannot read file")
    assert len(line) < 400


def test_csv_output_path_with_a_newline(work: Path) -> None:
    assert_one_error_line(run_runner(["simulate", str(work / "dint.yaml"), "--reference",
                                      str(work / "ref.csv"), "--duration", "0", "--csv",
                                      str(work / "no\nsuch" / "out.csv")]),
                          "no\\nsuch/out.csv: cannot write")


# --------------------------------------------------------------------------- options

@pytest.mark.parametrize(("args", "reason"), [
    (["validate", "M", "--seed", "-1"], "'--seed': -1 is not in the range x>=0"),
    (["validate", "M", "--seed", "abc"], "'--seed': 'abc' is not a valid integer"),
    (["validate", "M", "--points", "0"], "--points must be at least 1, got 0"),
    (["validate", "M", "--points", "-5"], "--points must be at least 1, got -5"),
    (["validate", "M", "--points", "100000"], "'--points': 100000 is not in the range x<=10000"),
    (["bench", "M", "--reference", "R", "--steps", "0"], "'--steps': 0 is not in the range"),
    (["bench", "M", "--reference", "R", "--steps", "-1"], "'--steps': -1 is not in the range"),
    (["bench", "M", "--reference", "R", "--steps", "1000"], "--steps 1000: the reference has"),
    (["bench", "M", "--reference", "R", "--repeat", "0"], "'--repeat': 0 is not in the range"),
    (["bench", "M", "--reference", "R", "--repeat", "1000000"],
     "'--repeat': 1000000 is not in the range 1<=x<=100"),
    (["simulate", "M", "--reference", "R", "--duration", "-1"],
     "'--duration': '-1' is not a finite number >= 0"),
    (["simulate", "M", "--reference", "R", "--duration", "nan"], "'nan' is not a finite"),
    (["simulate", "M", "--reference", "R", "--duration", "inf"], "'inf' is not a finite"),
    (["simulate", "M", "--reference", "R", "--duration", "-inf"], "'-inf' is not a finite"),
    (["simulate", "M", "--reference", "R", "--duration", "abc"], "'abc' is not a number"),
    (["compare", "M", "--reference", "R", "--no-nmpc", "--duration", "nan"], "is not a finite"),
    (["compare", "M", "--reference", "R", "--no-nmpc", "--duration", "-1e-9"], "not a finite"),
    (["simulate", "M"], "dint.yaml: no reference found (looked for "),
    (["check"], "Missing argument 'MODEL'"),
    (["check", "M", "--bogus"], "No such option '--bogus' (see '"),
    (["frobnicate"], "No such command 'frobnicate'"),
    (["check", "."], "is a directory"),
])
def test_bad_options_are_one_line(work: Path, args: list[str], reason: str) -> None:
    args = [str(work / "dint.yaml") if a == "M" else str(work / "ref.csv") if a == "R" else a
            for a in args]
    assert_one_error_line(run_runner(args), reason)


# ----------------------------------------------- memory and hangs: subprocess, 2 GiB, timeout

#: Run in one subprocess (one interpreter start for all): each CLI call through CliRunner, its
#: exit status, stdout and stderr (a traceback of anything that escaped, MemoryError included).
DRIVER = """
import json, sys, traceback
from click.testing import CliRunner
from slmpcgen.cli import main
answers = []
for args in json.load(sys.stdin):
    result = CliRunner().invoke(main, args)
    err = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        err += "Traceback: " + "".join(traceback.format_exception(result.exception))
    answers.append((result.exit_code, result.stdout, err))
json.dump(answers, sys.stdout)
"""


def _big_model(n: int) -> tuple[str, str]:
    names = [f"s{i}" for i in range(n)]
    model = (f"name: big\nstates: [{', '.join(names)}]\ninputs: [u]\ndynamics:\n"
             + "".join(f"  {s}: u\n" for s in names) + "outputs:\n"
             + "".join(f"  {s}: {s}\n" for s in names)
             + "mpc:\n  sample_time: 0.001\n  horizon: 2\n"
             f"  output_weights: [{', '.join('1' for _ in names)}]\n"
             "  input_rate_weights: [1]\n")
    return model, "t," + ",".join(names) + "\n0," + ",".join("0" for _ in names) + "\n"


#: id: (arguments, what the one line must hold); run in the folder of :func:`memory_answers`.
MEMORY_CASES: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "model_dev_zero": (["check", "/dev/zero"],
                       ("error: /dev/zero: not a regular file (a character device)",)),
    "model_fifo": (["build", "pipe", "-o", "out"], ("error: pipe: not a regular file (a FIFO)",)),
    "reference_dev_zero": (["simulate", "dint.yaml", "--reference", "/dev/zero"],
                           ("error: /dev/zero: not a regular file (a character device)",)),
    "reference_fifo": (["bench", "dint.yaml", "--reference", "pipe"],
                       ("error: pipe: not a regular file (a FIFO)",)),
    "model_sparse_3gb": (["check", "big.yaml"], (
        "big.yaml: file is 3000000000 bytes, more than the 1000000 a model file may have",)),
    "reference_sparse_3gb": (["simulate", "dint.yaml", "--reference", "big.csv"], (
        "big.csv: file is 3000000000 bytes, more than the 100000000 a reference file may have",)),
    "model_stat_says_zero": (["check", "/proc/kallsyms"], (
        "/proc/kallsyms: file has more than the 1000000 bytes a model file may have",)),
    "reference_stat_says_zero": (["simulate", "dint.yaml", "--reference", "/proc/self/pagemap"],
                                 ("/proc/self/pagemap: file has more than the 100000000 bytes "
                                  "a reference file may have",)),
    **{f"time_column_1e9_{command}": (
        [command, "dint.yaml", "--reference", "long.csv",
         *(["--no-nmpc"] if command == "compare" else [])],
        ("long.csv: the last time 1e+09 s at the sample time 0.1 s is 1e+10 samples, more "
         "than the 1000000 a closed loop of this model may have",))
       for command in ("simulate", "compare", "bench")},
    **{f"duration_{duration}_{command}": (
        [command, "dint.yaml", "--reference", "ref.csv", "--duration", duration, "--hold-last",
         *(["--no-nmpc"] if command == "compare" else [])],
        (f"--duration {float(duration):g} s at the sample time 0.1 s is ",
         "more than the 1000000 a closed loop of this model may have"))
       for command, duration in (("simulate", "1e12"), ("compare", "1e308"),
                                 ("simulate", "100000.1"))},
    # 20 states and outputs: 63 values a sample, 20,000,000 / 63 = 317,460 samples at most
    "large_model_fewer_samples": (
        ["simulate", "big20.yaml", "--reference", "big20.csv", "--duration", "400",
         "--hold-last"],
        ("--duration 400 s at the sample time 0.001 s is 4e+05 samples, more than the 317460 "
         "a closed loop of this model may have",)),
}


@pytest.fixture(scope="module")
def memory_answers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[int, str, str]]:
    folder = tmp_path_factory.mktemp("memory")
    (folder / "dint.yaml").write_text(VALID)
    (folder / "ref.csv").write_text(REFERENCE)
    (folder / "long.csv").write_text("t,x_ref\n0,0\n1e9,1\n")
    model, reference = _big_model(20)
    (folder / "big20.yaml").write_text(model)
    (folder / "big20.csv").write_text(reference)
    os.mkfifo(folder / "pipe")
    for name in ("big.yaml", "big.csv"):  # sparse: refused by their size, never read
        with open(folder / name, "wb") as handle:
            handle.truncate(3_000_000_000)
    cases = [args for args, _ in MEMORY_CASES.values()]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", DRIVER], input=json.dumps(cases), cwd=folder,
                          env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
                          preexec_fn=_limit_memory)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(zip(MEMORY_CASES, (tuple(a) for a in json.loads(proc.stdout))))


def _readable_beyond(path: str, size: int) -> bool:
    try:
        with open(path, "rb") as handle:
            return len(handle.read(size + 1)) > size
    except OSError:
        return False


@pytest.mark.parametrize("case", sorted(MEMORY_CASES))
def test_memory_and_hangs(memory_answers: dict[str, tuple[int, str, str]], case: str) -> None:
    """Under 2 GiB of address space and a timeout: one line, exit 2, before allocating."""
    args, needles = MEMORY_CASES[case]
    if "/proc/kallsyms" in args and not _readable_beyond("/proc/kallsyms", 1_000_000):
        pytest.skip("/proc/kallsyms is not readable or too short here")
    if "/proc/self/pagemap" in args and not _readable_beyond("/proc/self/pagemap", 100_000_000):
        pytest.skip("/proc/self/pagemap is not readable or too short here")
    assert_one_error_line(memory_answers[case], *needles)


def test_console_end_to_end(work: Path) -> None:
    """The real ``python -m slmpcgen.cli`` (no CliRunner), under the same limits."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "slmpcgen.cli", "simulate", "/dev/zero",
                           "--reference", "ref.csv"], cwd=work, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S, preexec_fn=_limit_memory)
    assert_one_error_line((proc.returncode, proc.stdout, proc.stderr),
                          "error: /dev/zero: not a regular file (a character device)")


def test_max_samples_of_a_large_model() -> None:
    from slmpcgen.model.spec import load_spec as load
    from slmpcgen.tools.simulate import MAX_SAMPLES, MAX_TRAJECTORY_VALUES, max_samples

    assert MAX_SAMPLES == 1_000_000 and MAX_TRAJECTORY_VALUES == 20_000_000
    spec = load(ROOT / "examples" / "vsa_reaction_wheel.yaml")
    per_sample = spec.nx + spec.nu + 2 * spec.ny + len(spec.constraints) + 2
    assert max_samples(spec) == min(MAX_SAMPLES, MAX_TRAJECTORY_VALUES // per_sample)


# --------------------------------------------------------------------------- -o

def test_output_on_a_link_and_on_a_file(work: Path) -> None:
    (work / "real").mkdir()
    (work / "link").symlink_to(work / "real")
    (work / "file").write_text("mine\n")
    assert_one_error_line(run_runner(["build", str(work / "dint.yaml"), "-o",
                                      str(work / "link")]),
                          "link is a symbolic link: slmpcgen build never writes through a link")
    assert_one_error_line(run_runner(["build", str(work / "dint.yaml"), "-o",
                                      str(work / "file")]), "file' is a file")
    assert list((work / "real").iterdir()) == []
    assert (work / "file").read_text() == "mine\n"


def test_output_with_a_read_only_osqp_folder(work: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A rebuild that must replace files in a read-only ``osqp/``. As root permissions do not
    stop anything, so there the refusal of the kernel is emulated (EACCES from ``os.replace``
    into ``osqp/``); otherwise the folder is really made read-only."""
    folder = work / "out"
    generate(load_spec(work / "dint.yaml"), folder, backend="osqp")
    (work / "dint.yaml").write_text(_model("horizon: 10", "horizon: 12"))  # other OSQP data
    osqp = folder / "osqp"
    if os.geteuid() == 0:
        real_replace = os.replace

        def replace(src: object, dst: object, *, src_dir_fd: int | None = None,
                    dst_dir_fd: int | None = None) -> None:
            where = os.readlink(f"/proc/self/fd/{dst_dir_fd}") if dst_dir_fd is not None else ""
            if Path(where).is_relative_to(osqp):
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
            real_replace(src, dst, src_dir_fd=src_dir_fd, dst_dir_fd=dst_dir_fd)  # type: ignore[arg-type]

        monkeypatch.setattr(output.os, "replace", replace)  # type: ignore[attr-defined]
        answer = run_runner(["build", str(work / "dint.yaml"), "-o", str(folder),
                             "--backend", "osqp"])
    else:
        modes = {p: p.stat().st_mode for p in [osqp, *osqp.rglob("*")] if p.is_dir()}
        for p in modes:
            p.chmod(0o555)
        try:
            answer = run_runner(["build", str(work / "dint.yaml"), "-o", str(folder),
                             "--backend", "osqp"])
        finally:
            for p, mode in modes.items():
                p.chmod(mode)
    assert_one_error_line(answer, f"{folder}: cannot write osqp/", "(Permission denied)")


@pytest.mark.parametrize("which", ["source", "header"])
def test_a_huge_file_in_a_generated_folder_is_not_read_whole(work: Path, which: str) -> None:
    """``validate --generated`` and ``bench --generated`` read the folder's files with a bound
    (MAX_GENERATED_FILE_BYTES): a sparse file of 3 GB (no disk used) in place of a generated
    file is one line, under a 2 GiB address-space limit (it was a MemoryError traceback)."""
    import subprocess
    import sys

    folder = work / "gen"
    assert run_runner(["build", str(work / "dint.yaml"), "-o", str(folder)])[0] == 0
    target = folder / ("dint.h" if which == "header" else "dint_model.c")
    with open(target, "r+b") as handle:
        handle.truncate(3 * 2**30)
    for command in (["validate", "--generated"], ["bench", "--reference", str(work / "ref.csv"),
                                                  "--generated"]):
        done = subprocess.run([sys.executable, "-m", "slmpcgen.cli", command[0],
                               str(work / "dint.yaml"), *command[1:], str(folder)],
                              capture_output=True, text=True, timeout=120,
                              preexec_fn=_limit_memory, check=False)
        assert "Traceback" not in done.stderr, done.stderr
        assert done.returncode in (1, 2), (command, done.returncode, done.stdout, done.stderr)
        said = done.stderr + done.stdout
        assert "more than the" in said or "stale" in said.lower(), (command, said)


# --------------------------------------------------------------------------- the manifest


def _edit_manifest(folder: Path, edit: Callable[[dict[str, Any]], None]) -> None:
    path = folder / "slmpcgen.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


MANIFEST_EDITS: dict[str, tuple[Callable[[dict[str, Any]], None], str]] = {
    # a compiler flag that would load code into the compiler
    "plugin_flag": (lambda d: d["sources"][0].update(flags="-fplugin=/tmp/evil.so"),
                    "sources, compiler flags or include folders are not those of"),
    "include_dir": (lambda d: d.update(include_dirs=["/usr/include/../../tmp"]),
                    "sources, compiler flags or include folders are not those of"),
    "extra_source": (lambda d: d["sources"].append({"path": "../../etc/x.c", "flags": ""}),
                     "sources, compiler flags or include folders are not those of"),
    "prefix_path": (lambda d: d.update(prefix="../dint"), "not the manifest this slmpcgen"),
    "unknown_backend": (lambda d: d.update(backend="evil\u001b[2J"),
                        "does not have (known: osqp, active_set, ipm)"),
    "not_json": (lambda d: d.clear(), "not the manifest slmpcgen build writes"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_EDITS))
def test_an_edited_manifest_is_refused_before_anything_compiles(work: Path, case: str) -> None:
    """slmpcgen.json is data in a folder a user hands us: the sources, flags and include
    folders compiled are this slmpcgen's backend's, never the file's, and a manifest that says
    otherwise is one line, exit 2 (validate and bench alike), before any compiler runs."""
    folder = work / "gen"
    assert run_runner(["build", str(work / "dint.yaml"), "-o", str(folder)])[0] == 0
    edit, needle = MANIFEST_EDITS[case]
    _edit_manifest(folder, edit)
    for command in (["validate", str(work / "dint.yaml"), "--generated", str(folder)],
                    ["bench", str(work / "dint.yaml"), "--reference", str(work / "ref.csv"),
                     "--generated", str(folder)]):
        line = assert_one_error_line(run_runner(command), needle)
        assert "\u001b" not in line
    assert not list(folder.rglob("*.o"))
