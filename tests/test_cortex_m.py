"""The generated controller builds for a Cortex-M4F (arm-none-eabi-gcc, hard-float FPv4-SP).

For the VSA example with every backend (osqp on both formulations), in double and in float32:
every C source compiles with the strict flags for the target (OSQP's with their per-file
silencers), the objects make a static library, ours reference no heap, stdio or exit symbol
(and in float32 no double routine), and arm-none-eabi-size gives the flash and RAM (printed;
run with ``-s`` to see them). Skipped when the cross compiler is not installed
(``.ci/install-tools.sh``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import EXAMPLES

from slmpcgen.cli import main
from slmpcgen.codegen.creal import PRECISION_OF, Real
from slmpcgen.codegen.emit import Generated, folder_sources, generate
from slmpcgen.formulations.choice import with_backend
from slmpcgen.formulations.layout import make_layout
from slmpcgen.model.spec import Backend, FormulationKind, load_spec
from slmpcgen.native import crossbuild
from slmpcgen.native.crossbuild import CrossBuild, cross_build, tool

if shutil.which("arm-none-eabi-gcc") is None:
    pytest.skip("arm-none-eabi-gcc not found: install Debian's gcc-arm-none-eabi and "
                "libnewlib-arm-none-eabi (bash .ci/install-tools.sh)", allow_module_level=True)

VSA = EXAMPLES / "vsa_reaction_wheel.yaml"
#: What the brief for the Cortex-M4F build fixes; crossbuild must compile with exactly these.
FLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16",
         "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror"]
#: Symbols that would mean a heap, printing or leaving the program (newlib's names included).
FORBIDDEN = frozenset({
    "malloc", "calloc", "realloc", "free", "_malloc_r", "_calloc_r", "_realloc_r", "_free_r",
    "sbrk", "_sbrk", "_sbrk_r",
    "printf", "fprintf", "sprintf", "snprintf", "vprintf", "vfprintf", "vsnprintf", "iprintf",
    "fiprintf", "puts", "fputs", "putchar", "fputc", "putc", "fwrite", "fflush", "perror",
    "_write", "_write_r", "_impure_ptr", "stdout", "stderr",
    "exit", "_exit", "abort", "atexit", "__assert_func", "__assert", "raise",
})


#: Double-precision routines: the soft-float double arithmetic of the EABI run-time (an M4F has
#: a single-precision FPU only) and the double functions of libm. The float build calls none.
DOUBLE_MATH = frozenset({
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "exp", "log",
    "log10", "sqrt", "pow", "fabs", "frexp", "ldexp", "floor", "ceil", "fmod", "fmax", "fmin",
    "hypot", "cbrt", "exp2", "log2"})


def _is_double_routine(name: str) -> bool:
    return name in DOUBLE_MATH or name.startswith(("__aeabi_d", "__aeabi_f2d", "__aeabi_i2d",
                                                   "__aeabi_ui2d", "__aeabi_l2d", "__aeabi_ul2d"))


CASES: tuple[tuple[Backend, Real, FormulationKind | None], ...] = (
    ("active_set", "double", None), ("osqp", "double", None), ("active_set", "float", None),
    ("osqp", "float", None), ("ipm", "double", None), ("ipm", "float", None),
    ("osqp", "double", "sparse"), ("osqp", "float", "sparse"))
#: Built with the VSA's actuator speeds soft (the sparse formulation's slacks as stage states),
#: and in mode sqp (the sparse formulation's stages along the plan, every interval's own).
EXTRA_CASES: tuple[tuple[Backend, Real, FormulationKind | None, str], ...] = (
    ("ipm", "float", None, "soft"), ("ipm", "float", None, "sqp"),
    ("ipm", "float", None, "equality"),
    ("osqp", "float", "sparse", "soft"), ("osqp", "float", "sparse", "sqp"))


@dataclass(frozen=True)
class Built:
    backend: Backend
    real: Real
    formulation: FormulationKind | None
    prefix: str
    generated: Generated
    cross: CrossBuild
    library: Path
    model: Path


@pytest.fixture(scope="module",
                params=[(*c, "") for c in CASES] + list(EXTRA_CASES),
                ids=[f"{b}-{r}" + (f"-{k}" if k else "") for b, r, k in CASES]
                + [f"{b}-{r}-{extra}" for b, r, _, extra in EXTRA_CASES])
def built(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Built:
    backend, real, kind, extra = request.param
    soft = extra == "soft"
    root = tmp_path_factory.mktemp(f"cortex_m_{backend}_{real}_{kind}_{extra}")
    model = VSA
    if extra == "sqp":
        model = root / VSA.name
        model.write_text(VSA.read_text(encoding="utf-8").replace(
            "\n  horizon:", "\n  mode: sqp\n  sqp_iterations: 2\n  horizon:", 1),
            encoding="utf-8")
    if extra == "equality":  # an equality row: the ipm's free multipliers
        model = root / VSA.name
        model.write_text(VSA.read_text(encoding="utf-8").replace(
            "  dth2: [-5, 5]", "  dth2: [0, 0]", 1), encoding="utf-8")
    if soft:
        model = root / VSA.name
        text = VSA.read_text(encoding="utf-8")
        soft_bound = "{bounds: [-5, 5], soft: {linear: 1000, quadratic: 10}}"
        for name in ("dth1", "dth2"):
            text = text.replace(f"  {name}: [-5, 5]", f"  {name}: {soft_bound}")
        model.write_text(text, encoding="utf-8")
    spec = with_backend(load_spec(model), backend, kind)
    assert bool(make_layout(spec, sizes_only=True).n_soft) == soft
    assert (spec.mpc.mode == "sqp") == (extra == "sqp")
    assert make_layout(spec, sizes_only=True).equalities == (extra == "equality")
    generated = generate(spec, root / spec.name, real=real)
    cross = cross_build(generated.folder, spec.name, out_dir=root / "obj")
    assert cross is not None
    library = root / f"lib{spec.name}.a"
    subprocess.run([tool("ar"), "rcs", str(library), *(str(o.obj) for o in cross.objects)],
                   check=True, capture_output=True)
    return Built(backend, real, kind, spec.name, generated, cross, library, model)


def _undefined(obj: Path) -> set[str]:
    out = subprocess.run([tool("nm"), "-u", str(obj)], capture_output=True, text=True,
                         check=True).stdout
    return {line.split()[-1] for line in out.splitlines() if line.strip()}


def test_the_flags_are_those_of_the_cortex_m4f_build() -> None:
    assert [*crossbuild.TARGET_FLAGS, *crossbuild.STRICT_FLAGS] == FLAGS


def test_every_source_compiles_into_a_static_library(built: Built) -> None:
    sources = folder_sources(built.generated.folder, built.prefix)
    assert [o.source for o in built.cross.objects] == \
        [s.relative_to(built.generated.folder) for s, _ in sources]
    ours = {o.source.name for o in built.cross.objects if o.ours}
    assert f"{built.prefix}.c" in ours and f"{built.prefix}_solver.c" in ours
    assert any(not o.ours for o in built.cross.objects) == (built.backend == "osqp")
    members = subprocess.run([tool("ar"), "t", str(built.library)], capture_output=True,
                             text=True, check=True).stdout.split()
    assert members == [o.obj.name for o in built.cross.objects]
    # for the target: v7E-M Thumb-2, single-precision FPU, floats passed in VFP registers
    header = subprocess.run([tool("readelf"), "-A", str(built.cross.objects[0].obj)],
                            capture_output=True, text=True, check=True).stdout
    for tag in ("Tag_CPU_arch: v7E-M", "Tag_THUMB_ISA_use: Thumb-2",
                "Tag_ABI_HardFP_use: SP only", "Tag_ABI_VFP_args: VFP registers"):
        assert tag in header, header


def test_our_objects_reference_no_heap_stdio_or_exit(built: Built) -> None:
    ours = [o for o in built.cross.objects if o.ours]
    seen: set[str] = set()
    for o in ours:
        undefined = _undefined(o.obj)
        seen |= undefined
        assert not undefined & FORBIDDEN, (o.source, sorted(undefined & FORBIDDEN))
    assert "memset" in seen  # nm did list what the objects need: the check is not vacuous


def test_the_float_build_calls_no_double_routine(built: Built) -> None:
    """float32 on an FPv4-SP: no soft-float double arithmetic, no double libm function, in
    our objects and in OSQP's (compiled with -fsingle-precision-constant). The double build is
    the control: it does call them, so the check can see them."""
    found = {o.source: {n for n in _undefined(o.obj) if _is_double_routine(n)}
             for o in built.cross.objects}
    if built.real == "float":
        assert not any(found.values()), {str(k): sorted(v) for k, v in found.items() if v}
    else:
        assert any(found.values())


def test_our_objects_hold_no_static_state(built: Built) -> None:
    """Every array lives in the caller's workspace: our objects have no data and no bss."""
    assert all(o.data == 0 and o.bss == 0 for o in built.cross.objects if o.ours), \
        [(o.source, o.data, o.bss) for o in built.cross.objects if o.ours]


def test_flash_and_ram(built: Built) -> None:
    objects = built.cross.objects
    flash = sum(o.text + o.data for o in objects)
    ram = sum(o.data + o.bss for o in objects)
    assert (flash, ram) == (built.cross.flash, built.cross.ram)
    assert flash > 0
    osqp_ram = sum(o.data + o.bss for o in objects if not o.ours)
    assert osqp_ram >= built.generated.solver_bytes  # OSQP's data, as build counts it
    ours_flash = sum(o.text + o.data for o in objects if o.ours)
    print(f"\n{built.backend} {built.real}: {built.cross.summary()}\n"
          f"  ours flash {ours_flash} B, OSQP flash {flash - ours_flash} B, OSQP RAM "
          f"{osqp_ram} B; the workspace struct (caller's RAM) {built.generated.workspace_bytes} B")


def test_the_library_links_into_example_main(built: Built, tmp_path: Path) -> None:
    """Linked with newlib's stubs (nosys) and libm: every symbol resolves."""
    folder = built.generated.folder
    main_o = tmp_path / "example_main.o"
    subprocess.run([tool("gcc"), *FLAGS, f"-I{folder}", "-c", str(folder / "example_main.c"),
                    "-o", str(main_o)], check=True, capture_output=True)
    elf = tmp_path / "example_main.elf"
    done = subprocess.run([tool("gcc"), *crossbuild.TARGET_FLAGS, "--specs=nosys.specs",
                           "-Wl,--gc-sections", str(main_o), str(built.library), "-lm",
                           "-o", str(elf)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    size = subprocess.run([tool("size"), "-B", "-d", str(elf)], capture_output=True, text=True,
                          check=True).stdout.splitlines()[1].split()
    text, data, bss = (int(v) for v in size[:3])
    assert bss >= built.generated.workspace_bytes  # the example's static workspace
    print(f"\n{built.backend} {built.real}: example_main.elf text {text} B, data {data} B, "
          f"bss {bss} B")


def test_build_prints_flash_and_ram(built: Built, tmp_path: Path) -> None:
    kind = ["--formulation", built.formulation] if built.formulation else []
    result = CliRunner().invoke(main, ["build", str(built.model), "-o", str(tmp_path / "out"),
                                       "--backend", built.backend, "--precision",
                                       PRECISION_OF[built.real], *kind])
    assert result.exit_code == 0, result.output
    line = result.output.splitlines()[-1]
    found = re.fullmatch(r"Cortex-M4F \(arm-none-eabi-gcc [\d.]+, -O2\): flash (\d+) B "
                         r"\([\d.]+ KiB\), RAM (\d+) B \([\d.]+ KiB\) data\+bss besides the "
                         r"workspace; (\d+) files cross-compiled in [\d.]+ s", line)
    assert found, line
    assert (int(found[1]), int(found[2]), int(found[3])) == \
        (built.cross.flash, built.cross.ram, len(built.cross.objects))


def test_build_without_the_cross_compiler_says_so_in_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(crossbuild, "TOOL_PREFIX", "nonexistent-arm-")
    result = CliRunner().invoke(main, ["build", str(VSA), "-o", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[-1] == \
        "Cortex-M4F: nonexistent-arm-gcc not found, no flash/RAM"
    assert "flash" not in result.output.replace("no flash/RAM", "")


def test_a_source_that_does_not_cross_compile_is_named(tmp_path: Path) -> None:
    spec = load_spec(VSA)
    folder = generate(spec, tmp_path / spec.name).folder
    model_c = folder / f"{spec.name}_model.c"
    model_c.write_text(model_c.read_text() + "\nstatic int unused_by_anyone;\n")
    with pytest.raises(crossbuild.CrossBuildError, match=rf"{spec.name}_model\.c:\d+:\d+: "
                       r"error: 'unused_by_anyone' defined but not used"):
        cross_build(folder, spec.name)
