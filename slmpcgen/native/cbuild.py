"""C sources -> a loaded cffi extension (rendering them is :mod:`slmpcgen.codegen.templates`).

:func:`load_c` compiles C sources into an out-of-line API-mode cffi extension under a name
unique to its inputs (several builds coexist in one process) and imports it.

The generated sources are compiled by the C compiler directly with the strict flags
(``-std=c99 -pedantic -Werror`` by default) so its diagnostics can be captured; cffi's own
wrapper is then compiled with the interpreter's flags plus :data:`WRAPPER_COMPILE_ARGS`,
because it is not ``-pedantic`` clean (it converts between object and function pointers).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import importlib.util
import os
import re
import shlex
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import cffi

from slmpcgen.errors import BuildError
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES
from slmpcgen.model.yamlio import read_limited

DEFAULT_COMPILE_ARGS: tuple[str, ...] = (
    "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror")
#: cffi's wrapper: only the errors that catch a ``cdef`` disagreeing with the headers (a name
#: they do not declare, a pointer of another type); it is not ``-pedantic`` clean.
WRAPPER_COMPILE_ARGS: tuple[str, ...] = (
    "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types")

_ERROR_LINE = re.compile(r"\berror\b", re.IGNORECASE)


@dataclass(frozen=True)
class LoadedC:
    """A compiled and imported cffi extension."""

    ffi: Any  # the extension's cffi.FFI instance (cffi ships no type hints)
    lib: Any  # its functions and integer constants
    module_name: str
    path: Path


def _module_name(cdef: str, sources: Sequence[Path], headers: Sequence[str],
                 include_dirs: Sequence[Path], args: Sequence[str]) -> str:
    """``_slmpc_`` + a hash of everything that goes into the build."""
    digest = hashlib.sha256()

    def add(text: str | bytes) -> None:
        data = text.encode() if isinstance(text, str) else text
        digest.update(len(data).to_bytes(8, "little") + data)

    def read(path: Path) -> bytes:
        return read_limited(path, MAX_GENERATED_FILE_BYTES, "a file of a generated folder",
                            lambda reason: BuildError(f"{path}: {reason}"))

    add(cdef)
    for source in sources:
        add(str(source))
        add(read(source))
    for header in headers:
        add(header)
    for folder in include_dirs:
        add(str(folder))
        for path in sorted(folder.glob("*.h")):
            add(path.name)
            add(read(path))
    for arg in args:
        add(arg)
    add(sys.version)
    return f"_slmpc_{digest.hexdigest()[:20]}"


def _compiler() -> list[str]:
    """The C compiler command the interpreter's extensions are built with (``$CC`` wins)."""
    command = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
    return shlex.split(str(command))


def _first_error(output: str, fallback: str) -> str:
    """The first line of compiler output that reports an error, else the first line."""
    lines = [line.strip() for line in output.splitlines() if line.strip()]
    for line in lines:
        if _ERROR_LINE.search(line):
            return line
    return lines[0] if lines else fallback


def _compile_object(source: Path, obj: Path, include_dirs: Sequence[Path],
                    args: Sequence[str]) -> None:
    shared = shlex.split(str(sysconfig.get_config_var("CCSHARED") or "-fPIC"))
    command = [*_compiler(), *shared, *args, *(f"-I{d}" for d in include_dirs),
               "-c", str(source), "-o", str(obj)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, check=False)
    except OSError as exc:
        raise BuildError(f"cannot run the C compiler {command[0]!r}: {exc.strerror}") from None
    if done.returncode != 0:
        raise BuildError(_first_error(done.stderr + done.stdout,
                                      f"{command[0]} failed on {source.name}"))


@contextmanager
def _captured_output() -> Iterator[IO[str]]:
    """Send file descriptors 1 and 2 (the compiler that distutils spawns) to a temporary file."""
    with tempfile.TemporaryFile(mode="w+", encoding="utf-8", errors="replace") as log:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            yield log
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def load_c(cdef: str, sources: Sequence[Path], include_dirs: Sequence[Path], build_dir: Path,
           extra_compile_args: Sequence[str] = DEFAULT_COMPILE_ARGS, *,
           headers: Sequence[str] = (),
           source_flags: Mapping[Path, Sequence[str]] | None = None) -> LoadedC:
    """Compile C sources into a cffi extension and import it.

    Parameters
    ----------
    cdef
        The declarations Python may use, in cffi's ``cdef`` syntax.
    sources
        C files to compile with ``extra_compile_args`` and link into the extension.
    include_dirs
        Folders searched for headers, by the sources and by the extension.
    build_dir
        Where the objects, the wrapper and the extension are written (created if missing).
    extra_compile_args
        Compiler flags for ``sources`` only; cffi's wrapper gets the interpreter's flags plus
        :data:`WRAPPER_COMPILE_ARGS`.
    source_flags
        Extra flags for single sources (for example the warnings one vendored file is known to
        raise), appended to ``extra_compile_args`` for that file only.
    headers
        Headers the extension ``#include``s to declare what ``cdef`` names, so the compiler
        checks the ``cdef`` against them. When empty, ``cdef`` itself is pasted as the
        declarations (it must then be plain C).

    Returns
    -------
    LoadedC
        The extension's ``ffi`` and ``lib``. Its module name hashes every input, so different
        builds load side by side and an identical one is reused.

    Raises
    ------
    BuildError
        The compiler rejected a source, the ``cdef`` or the wrapper; the message is the first
        error line the compiler printed.
    """
    sources = [Path(s).resolve() for s in sources]
    include_dirs = [Path(d).resolve() for d in include_dirs]
    args = list(extra_compile_args)
    per_file = {Path(k).resolve(): list(v) for k, v in (source_flags or {}).items()}
    name = _module_name(cdef, sources, headers, include_dirs,
                        [*args, *(f"{k}:{' '.join(v)}" for k, v in sorted(per_file.items()))])
    build_dir = Path(build_dir).resolve()

    loaded = sys.modules.get(name)
    if loaded is None:
        object_dir = build_dir / name
        object_dir.mkdir(parents=True, exist_ok=True)
        objects = []
        for i, source in enumerate(sources):
            obj = object_dir / f"{i}_{source.stem}.o"
            _compile_object(source, obj, include_dirs, [*args, *per_file.get(source, [])])
            objects.append(obj)

        ffi = cffi.FFI()
        try:
            ffi.cdef(cdef)
        except cffi.CDefError as exc:
            raise BuildError(f"cdef: {str(exc).splitlines()[0]}") from None
        preamble = "".join(f'#include "{h}"\n' for h in headers) if headers else cdef
        ffi.set_source(name, preamble, include_dirs=[str(d) for d in include_dirs],
                       extra_objects=[str(o) for o in objects],
                       extra_compile_args=list(WRAPPER_COMPILE_ARGS),
                       libraries=["m"] if os.name == "posix" else [])
        failure = ""
        with _captured_output() as log:
            try:
                built = str(ffi.compile(tmpdir=str(build_dir), verbose=False))
            except (cffi.VerificationError, OSError) as exc:
                failure = str(exc) or type(exc).__name__
            log.seek(0)
            output = log.read()
        if failure:
            raise BuildError(_first_error(output, failure))
        return import_extension(Path(built))
    return LoadedC(ffi=loaded.ffi, lib=loaded.lib, module_name=name,
                   path=Path(str(loaded.__file__)))


def import_extension(path: Path) -> LoadedC:
    """Import an extension :func:`load_c` built (``path``: its file, possibly copied elsewhere,
    for example to a Dask worker), without compiling; an extension of that name already imported
    in this process is reused."""
    name = Path(path).name.split(".", 1)[0]
    loaded = sys.modules.get(name)
    if loaded is None:
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise BuildError(f"cannot import the built extension {path}")
        loaded = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(loaded)
        except ImportError as exc:
            raise BuildError(f"cannot import the built extension: {exc}") from None
        sys.modules[name] = loaded
    return LoadedC(ffi=loaded.ffi, lib=loaded.lib, module_name=name,
                   path=Path(str(loaded.__file__)))
