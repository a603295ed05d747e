"""The orchestration of ``slmpcgen bench``: load the model and its reference, record the
reference closed loop, generate (or check) the controller's folder, build and replay the C
harness on the recording, and summarize both sides into one :class:`BenchResult`."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from slmpcgen.backends.registry import serves
from slmpcgen.codegen.creal import PRECISION_OF, Real
from slmpcgen.codegen.emit import generate
from slmpcgen.formulations.choice import resolve, with_backend
from slmpcgen.formulations.layout import make_layout
from slmpcgen.formulations.registry import named as named_formulation
from slmpcgen.formulations.sparse import backend_stage_solver, stacked_size
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Backend, FormulationKind, Mode, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.bench.errors import BenchError
from slmpcgen.tools.bench.harness import (
    FolderBuild,
    build_harness,
    check_folder,
    compiler_command,
    describe_machine,
    replay_c,
)
from slmpcgen.tools.bench.recording import (
    Progress,
    find_reference,
    record,
    truncate,
    write_recording,
)
from slmpcgen.tools.bench.statistics import BenchResult, summarize
from slmpcgen.tools.simulate import load_reference


def run_bench(model_file: str | Path, reference_file: str | Path | None = None,
              steps: int | None = None, repeat: int = 3, generated: str | Path | None = None,
              progress: Progress | None = None, backend: Backend | None = None,
              real: Real | None = None, mode: Mode | None = None,
              formulation: FormulationKind | None = None) -> BenchResult:
    """Measure the generated C controller of ``model_file`` against the reference controller.

    Parameters
    ----------
    model_file
        The model YAML.
    reference_file
        The reference CSV; default: :func:`find_reference`.
    steps
        Number of control steps (the first ones of the closed loop); default: the whole
        reference.
    repeat
        Replays of the recorded steps on each side; per-step minima are kept.
    generated
        An existing generated folder of this model file; default: generate into a temporary
        folder.
    backend
        The QP solver to generate (default: the model file's); not with ``generated``.
    formulation
        The kind of QP to build (``--formulation``; default: the model file's, or the
        backend's).
    progress
        Wraps the closed loop's step iterator (a progress bar), or ``None``.

    Returns
    -------
    BenchResult

    Raises
    ------
    SlmpcgenError
        Bad model, reference, arguments or folder; the compiler or the harness failed.
    """
    if repeat < 1:
        raise BenchError(f"--repeat {repeat}: must be at least 1")
    spec = load_spec(model_file)
    reference_path = find_reference(model_file, spec, reference_file)
    full = load_reference(reference_path, spec, None)
    reference = truncate(full, steps)
    folder = Path(generated) if generated is not None else None
    if folder is not None:
        check_folder(folder, spec)
    cc = compiler_command()
    machine = describe_machine(cc)
    numeric = NumericModel(build_symbolic(spec))
    chosen = (FolderBuild(folder, spec.name).mode() if folder is not None
              else (mode or spec.mpc.mode))
    if folder is not None:
        built = FolderBuild(folder, spec.name).record
        kind = named_formulation(built.formulation).kind
        spec = with_backend(spec, built.backend, kind)  # the reference of the folder's build
    else:
        if backend is not None and formulation is not None and not serves(backend, formulation):
            raise BenchError(f"backend {backend} does not solve the {formulation} QP")
        spec = resolve(with_backend(spec, backend, formulation), real)
        kind = spec.mpc.formulation
    recording = record(spec, numeric, reference, repeat, progress, chosen, kind)
    with tempfile.TemporaryDirectory(prefix="slmpcgen-bench-") as tmp:
        if folder is None:
            folder = Path(tmp) / spec.name
            made = generate(spec, folder, real=real, mode=mode)
            ws_bytes, solver_bytes = made.workspace_bytes, made.solver_bytes
        else:  # the numbers generate reported, from the folder's manifest
            ws_bytes, solver_bytes = FolderBuild(folder, spec.name).ram()
        exe = build_harness(folder, spec.name, Path(tmp) / "build", cc)
        data = Path(tmp) / "recording.bin"
        write_recording(data, recording)
        replay = replay_c(exe, data, recording.steps, spec.nu, repeat)
        built = FolderBuild(folder, spec.name).record
    used = built.backend
    result = summarize(spec, str(model_file), str(reference_path), recording, replay, machine,
                       ws_bytes, solver_bytes, used)
    sizes = make_layout(spec, sizes_only=True)
    solver = "ipm" if kind == "sparse" and backend_stage_solver(spec, sizes) is None else "osqp"
    if kind == "sparse":  # the stacked stage-wise QP the C solves
        n_var, n_con = stacked_size(sizes.horizon, sizes.stage_size, sizes.stage_inputs,
                                    sizes.stage_rows)
        result = dataclasses.replace(result, n_var=n_var, n_con=n_con)
    return dataclasses.replace(result, precision=PRECISION_OF[built.real], mode=built.mode,
                               formulation=kind, reference_solver=solver)
