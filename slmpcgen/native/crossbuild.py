"""Cross-compile a generated folder for a Cortex-M4F and measure it with ``arm-none-eabi-size``.

Every C source of the folder (:func:`slmpcgen.codegen.manifest.folder_sources`: ours with the strict
flags,
OSQP's with the same flags and its per-file silencers) is compiled to an object with
``arm-none-eabi-gcc`` for a Cortex-M4 with its single-precision FPU (hard-float ABI), in
parallel; flash is text + data (``.rodata`` counts as text), RAM is data + bss of the objects.
The workspace struct is not in them: the caller declares it (``static <name>_workspace ws;``),
and ``slmpcgen build`` prints its size on its own line. Nothing here runs when the compiler is
not installed (``.ci/install-tools.sh`` installs Debian's).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from slmpcgen.codegen.manifest import folder_sources, read_build
from slmpcgen.errors import SlmpcgenError

#: The GNU Arm Embedded tools: ``<prefix>gcc``, ``<prefix>size``, ``<prefix>ar``, ``<prefix>nm``.
TOOL_PREFIX = "arm-none-eabi-"
#: Cortex-M4F: Thumb-2, the FPv4-SP FPU, floating-point arguments in FPU registers.
TARGET_FLAGS: tuple[str, ...] = ("-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard",
                                 "-mfpu=fpv4-sp-d16")
#: The flags every source is compiled with (OSQP's add their silencers).
STRICT_FLAGS: tuple[str, ...] = ("-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror")
TIMEOUT_SECONDS = 600.0


class CrossBuildError(SlmpcgenError):
    """A source of the generated folder does not cross-compile, or a tool failed."""


@dataclass(frozen=True)
class ObjectSize:
    """One compiled object and its sections, as ``arm-none-eabi-size`` counts them."""

    source: Path  # relative to the generated folder
    obj: Path
    ours: bool  # False for OSQP's sources (under osqp/)
    text: int
    data: int
    bss: int


@dataclass(frozen=True)
class CrossBuild:
    """The result of :func:`cross_build`."""

    compiler: str  # e.g. "arm-none-eabi-gcc 12.2.1"
    objects: tuple[ObjectSize, ...]
    seconds: float

    @property
    def flash(self) -> int:
        """Bytes of flash: text (code and constants) + data (initial values)."""
        return sum(o.text + o.data for o in self.objects)

    @property
    def ram(self) -> int:
        """Bytes of static RAM in the objects: data + bss (the workspace is the caller's)."""
        return sum(o.data + o.bss for o in self.objects)

    def summary(self) -> str:
        """The line ``slmpcgen build`` prints."""
        return (f"Cortex-M4F ({self.compiler}, -O2): flash {self.flash} B "
                f"({self.flash / 1024:.1f} KiB), RAM {self.ram} B ({self.ram / 1024:.1f} KiB) "
                f"data+bss besides the workspace; {len(self.objects)} files cross-compiled in "
                f"{self.seconds:.2f} s")


def tool(name: str) -> str:
    """The full name of one of the cross tools (``gcc``, ``size``, ``ar``, ``nm``)."""
    return TOOL_PREFIX + name


def find_compiler() -> str | None:
    """The cross compiler's path, or None when it is not installed."""
    return shutil.which(tool("gcc"))


def include_flags(folder: Path) -> tuple[str, ...]:
    """``-I`` flags of a generated folder (its own headers and its vendor's), from its
    manifest."""
    return tuple(f"-I{path}" for path in read_build(folder).include_paths())


def _run(command: Sequence[str]) -> str:
    try:
        done = subprocess.run(list(command), capture_output=True, text=True,
                              timeout=TIMEOUT_SECONDS, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise CrossBuildError(f"cannot run {command[0]} ({exc})") from None
    if done.returncode != 0:
        lines = [line.strip() for line in done.stderr.splitlines() if line.strip()]
        first = next((line for line in lines if "error:" in line),
                     lines[0] if lines else f"exit status {done.returncode}")
        raise CrossBuildError(f"{command[0]} failed: {first}")
    return done.stdout


def compile_folder(folder: Path, prefix: str, out_dir: Path,
                   jobs: int | None = None) -> tuple[tuple[Path, Path, bool], ...]:
    """Compile every C source of ``folder`` to an object under ``out_dir`` (same relative
    paths), in parallel; returns (source relative to the folder, object, ours) per source."""
    sources = folder_sources(folder, prefix)
    includes = include_flags(folder)
    plan: list[tuple[Path, Path, bool, tuple[str, ...]]] = []
    for source, extra in sources:
        relative = source.relative_to(folder)
        obj = out_dir / relative.with_suffix(".o")
        obj.parent.mkdir(parents=True, exist_ok=True)
        command = (tool("gcc"), *TARGET_FLAGS, *STRICT_FLAGS, *extra.split(), *includes,
                   "-c", str(source), "-o", str(obj))
        plan.append((relative, obj, relative.parent == Path("."), command))
    # largest first, so that the longest compilation does not start last
    order = sorted(plan, key=lambda item: -(folder / item[0]).stat().st_size)
    with ThreadPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as pool:
        for future in [pool.submit(_run, item[3]) for item in order]:
            future.result()
    return tuple((relative, obj, ours) for relative, obj, ours, _ in plan)


def measure(objects: Sequence[Path]) -> tuple[tuple[int, int, int], ...]:
    """(text, data, bss) of each object, from ``arm-none-eabi-size`` (Berkeley format)."""
    rows = _run((tool("size"), "-B", "-d", *(str(o) for o in objects))).splitlines()[1:]
    if len(rows) != len(objects):
        raise CrossBuildError(f"{tool('size')}: expected {len(objects)} rows, got {len(rows)}")
    sizes = []
    for row in rows:
        text, data, bss = (int(v) for v in row.split()[:3])
        sizes.append((text, data, bss))
    return tuple(sizes)


def cross_build(folder: Path, prefix: str, out_dir: Path | None = None,
                jobs: int | None = None) -> CrossBuild | None:
    """Cross-compile ``folder`` for a Cortex-M4F and measure its objects; None when the cross
    compiler is not installed. The objects are kept in ``out_dir`` when given, else compiled
    in a temporary folder that is removed."""
    if find_compiler() is None:
        return None
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="slmpcgen-arm-") as tmp:
        where = Path(tmp) if out_dir is None else out_dir
        compiled = compile_folder(folder, prefix, where, jobs)
        sizes = measure([obj for _, obj, _ in compiled])
    version = _run((tool("gcc"), "-dumpversion")).strip()
    objects = tuple(ObjectSize(relative, obj, ours, *size)
                    for (relative, obj, ours), size in zip(compiled, sizes))
    return CrossBuild(f"{tool('gcc')} {version}", objects, time.perf_counter() - start)
