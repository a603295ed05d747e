"""The files of a generated controller: the list every controller has, the formulation's and
the backend's, and the C sources among them (the one place these names are listed)."""

from __future__ import annotations

from slmpcgen.backends.base import OutputFile, SolverBackend
from slmpcgen.backends.registry import backend as backend_of
from slmpcgen.codegen.output import MANIFEST
from slmpcgen.formulations.base import Formulation
from slmpcgen.formulations.registry import FORMULATIONS
from slmpcgen.model.spec import Backend

#: The files every controller has, in the order they are written: these, the formulation's
#: condensing (:data:`CONDENSE_FILE`) after ``{p}.c``, then the backend's files.
OUTPUT_FILES: tuple[OutputFile, ...] = (
    OutputFile("controller.h.j2", "{p}.h"),
    OutputFile("data.h.j2", "{p}_data.h"),
    OutputFile("controller.c.j2", "{p}.c", source=True),
    OutputFile("model.h.j2", "{p}_model.h"),
    OutputFile("model.c.j2", "{p}_model.c", source=True),
    OutputFile("linalg.h.j2", "{p}_linalg.h"),
    OutputFile("linalg.c.j2", "{p}_linalg.c", source=True),
    OutputFile("Makefile.j2", "Makefile"),
    OutputFile("cmake.j2", "{p}.cmake"),
    OutputFile("example_main.c.j2", "example_main.c"),
)
#: What the generated Makefile builds in the folder besides each source's object (``.o``).
MAKE_PRODUCTS = ("lib{p}.a", "example_main")


#: The file the formulation's condensing template becomes.
CONDENSE_FILE = "{p}_condense.c"


def controller_files(backend: SolverBackend,
                     formulation: Formulation | None = None) -> tuple[OutputFile, ...]:
    """Every template of a controller with ``backend`` and ``formulation`` (default: the first
    registered; every formulation writes the same names) and the file it becomes."""
    chosen = formulation if formulation is not None else next(iter(FORMULATIONS.values()))
    condense = OutputFile(chosen.condense_template, CONDENSE_FILE, source=True)
    return (*OUTPUT_FILES[:3], condense, *OUTPUT_FILES[3:], *backend.files)


def our_sources(backend: Backend | SolverBackend) -> tuple[str, ...]:
    """Our C sources of a controller with this backend (``{p}`` for the prefix), in the order
    the build files list them: the controller's, its solver file, then the backend's others."""
    chosen = backend_of(backend) if isinstance(backend, str) else backend
    head = [f.name for f in OUTPUT_FILES[:3] if f.source]  # {p}.c (the condensing follows)
    tail = [f.name for f in OUTPUT_FILES[3:] if f.source]
    solver = [f.name for f in chosen.files if f.source]
    return (*head, CONDENSE_FILE, *solver[:1], *tail, *solver[1:])


def output_file_names(prefix: str, backend: Backend) -> tuple[str, ...]:
    """Every name a build with ``backend`` puts in its folder, relative, in the order of
    :func:`controller_files` (every mode writes the same names): our templates' files, the
    backend's vendor sources, the manifest, and what ``make`` builds there. Two equal names
    (case folded) mean one file would overwrite another (``spec`` refuses such model names)."""
    chosen = backend_of(backend)
    files = [f.name.format(p=prefix) for f in controller_files(chosen)]
    files += [src.path.format(p=prefix) for src in chosen.vendor_sources("double")]
    files.append(MANIFEST)
    files += [f"{f[:-2]}.o" for f in files if f.endswith(".c")]
    files += [product.format(p=prefix) for product in MAKE_PRODUCTS]
    return tuple(files)
