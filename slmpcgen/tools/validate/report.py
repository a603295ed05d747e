"""What ``slmpcgen validate`` does and says: :func:`validate_model` builds (or takes) the
generated folder, compiles it and runs every check into a :class:`Report`, whose
:attr:`Report.passed` is the exit decision (a skipped check is not a pass), and
:func:`format_report` gives the text it prints."""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from slmpcgen.backends.registry import serves
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.emit import generate
from slmpcgen.codegen.manifest import Mismatch
from slmpcgen.formulations.choice import with_backend
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Backend, FormulationKind, ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.validate.checks import Progress, StageCheck, run_all
from slmpcgen.tools.validate.points import DEFAULT_POINTS, DEFAULT_SEED
from slmpcgen.tools.validate.subject import Subject, folder_mismatch
from slmpcgen.tools.validate.tolerance import (
    ValidationUsageError,
    parse_tolerances,
    stage_tolerances,
    tolerances,
)


@dataclass(frozen=True)
class Report:
    """What ``slmpcgen validate`` found."""

    spec: ModelSpec
    folder: str  # the folder validated, or "" when built into a temporary one
    count: int
    seed: int
    tolerances: Mapping[str, float]
    checks: tuple[StageCheck, ...]
    mismatch: Mismatch | None  # why the folder is not the model's build (nothing checked)
    real: Real = "double"  # the generated floating type (its default tolerances)
    #: The runtime parameters of each round of checks (StageCheck.parameters indexes it).
    parameter_sets: tuple[tuple[float, ...], ...] = ()

    @property
    def passed(self) -> bool:
        """Every check ran and passed (a skipped check is not a pass: exit status 1)."""
        return self.mismatch is None and bool(self.checks) and all(c.passed for c in self.checks)


def validate_model(model: str | Path, count: int = DEFAULT_POINTS, seed: int = DEFAULT_SEED,
                   generated: str | Path | None = None, tol: Sequence[str] = (),
                   real: Real | None = None, progress: Progress | None = None,
                   backend: Backend | None = None,
                   formulation: FormulationKind | None = None) -> Report:
    """``slmpcgen validate``: build ``model`` into a temporary folder (or take the
    ``generated`` folder, which must be the build of the model file as it is now), compile it
    and run every check. ``backend`` and ``formulation`` override the model file's for the
    fresh build (``--backend``, ``--formulation``; a ``generated`` folder is what it is).

    Raises
    ------
    SlmpcgenError
        On an input error: the model file, the folder, ``tol``, the compiler.
    """
    overrides = parse_tolerances(tol)
    if count < 1:
        raise ValidationUsageError(f"--points must be at least 1, got {count}")
    spec = load_spec(model)
    if generated is not None and (backend is not None or formulation is not None):
        raise ValidationUsageError("--backend and --formulation choose a fresh build: not "
                                   "with --generated (the folder's manifest says its backend)")
    if backend is not None and formulation is not None and not serves(backend, formulation):
        raise ValidationUsageError(f"backend {backend} does not solve the {formulation} QP")
    spec = with_backend(spec, backend, formulation)
    numeric = NumericModel(build_symbolic(spec))
    with tempfile.TemporaryDirectory(prefix="slmpcgen-validate-") as tmp:
        if generated is None:
            folder = Path(tmp) / spec.name
            generate(spec, folder, real=real)
        else:
            folder = Path(generated)
            mismatch = folder_mismatch(spec, folder)
            if mismatch is not None:
                chosen = real or spec.codegen.real
                return Report(spec, str(folder), count, seed, tolerances(overrides, chosen), (),
                              mismatch, chosen)
        controller = GeneratedController(folder, Path(tmp) / "build")
        sets = parameter_sets(spec, seed)
        values = tolerances(overrides, controller.real)
        found: list[StageCheck] = []
        for index, params in enumerate(sets):
            reference = numeric
            if params:  # the C keeps them through its resets (GeneratedController)
                assert controller.set_parameters(np.array(params)) == "ok"
                reference = numeric.with_parameters(np.array(params))
            subject = Subject(spec, controller, reference)
            found += [replace(c, parameters=index)
                      for c in run_all(subject, count, seed, values, progress)]
    return Report(spec, "" if generated is None else str(generated), count, seed, values,
                  tuple(found), None, controller.real, sets)


#: Seeded draws of the runtime parameters validate checks besides the model file's values.
PARAMETER_DRAWS = 2


def parameter_sets(spec: ModelSpec, seed: int) -> tuple[tuple[float, ...], ...]:
    """The runtime parameters of each round of checks: the model file's values, then
    :data:`PARAMETER_DRAWS` seeded uniform draws in each parameter's ``range``; one empty set
    for a model without runtime parameters."""
    runtime = spec.runtime_parameters
    if not runtime:
        return ((),)
    rng = np.random.default_rng([seed, 7919])
    draws = [tuple(float(rng.uniform(r.lower, r.upper)) for r in runtime)
             for _ in range(PARAMETER_DRAWS)]
    return (tuple(r.value for r in runtime), *draws)


def _number(value: float) -> str:
    return f"{value:.2e}" if value != float("inf") else "inf"


def format_report(report: Report) -> str:
    """The text ``slmpcgen validate`` prints: a table of the checks, one row per stage and
    point class; a failed row names the point and the entry of its worst error, and lists its
    problems below."""
    spec = report.spec
    where = ("built into a temporary folder" if not report.folder else
             f"{report.folder}/" if report.mismatch is not None else
             f"{report.folder}/ (its manifest names the model file's sha256)")
    lines = [f"validate {spec.name}: {spec.file} (sha256 {spec.sha256[:16]})",
             f"generated C: {where}"]
    if report.mismatch is not None:
        label = "STALE" if report.mismatch.stale else "WRONG FOLDER"
        return "\n".join([*lines, "", f"{label}: {report.mismatch.message}", "",
                          "FAILED: the folder is not the build of this model file (nothing "
                          "checked)"])
    lines += [f"points: {report.count} per class, seed {report.seed} (box: the model's box, "
              "near: the operating region)",
              "a stage passes when its worst rel (the error over the reference array's norm, "
              "or its terms') is at most rel tol", "",
              f"{'stage':<16}{'class':<7}{'points':>6}{'worst abs':>11}{'worst rel':>11}"
              f"{'rel tol':>11}  result"]
    shown_set = -1
    for c in report.checks:
        if report.parameter_sets and report.parameter_sets[c.parameters] \
                and c.parameters != shown_set:
            shown_set = c.parameters
            named = ", ".join(f"{r.name} = {v:.6g}" for r, v in zip(
                spec.runtime_parameters, report.parameter_sets[c.parameters]))
            origin = "the model file's" if c.parameters == 0 else "seeded draw in the ranges"
            lines.append(f"runtime parameters ({origin}): {named}")
        notes = [] if c.passed else [c.where]
        if c.stage == "solver" and c.drawn:
            notes.append(f"HiGHS-feasible QPs: {c.points} of {c.drawn} drawn"
                         + (f", {c.pulled} pulled towards x0" if c.pulled else ""))
        if c.stage == "solver" and c.statuses:
            counts = ", ".join(f"{s} {c.statuses.count(s)}" for s in sorted(set(c.statuses)))
            notes.append(f"C step: {counts}")
        note = "; ".join(notes)
        if c.skipped:
            lines.append(f"{c.stage:<16}{c.point_class:<7}{'-':>6}{'-':>11}{'-':>11}"
                         f"{c.tolerance:>11g}  skip   {c.skipped}")
            continue
        lines.append(f"{c.stage:<16}{c.point_class:<7}{c.points:>6}{_number(c.max_abs):>11}"
                     f"{_number(c.max_rel):>11}{c.tolerance:>11g}  "
                     f"{c.result:<6} {note}".rstrip())
        shown = c.problems[:5]
        lines += [f"    {problem}" for problem in shown]
        if len(c.problems) > len(shown):
            lines.append(f"    ... and {len(c.problems) - len(shown)} more")
    defaults = stage_tolerances(report.real)
    changed = [f"{s}={v:g}" for s, v in report.tolerances.items() if v != defaults[s].value]
    if changed:
        lines.append(f"tolerances changed: {', '.join(changed)}")
    failed = [c for c in report.checks if c.failed]
    skipped = [c for c in report.checks if c.skipped]
    passed = len(report.checks) - len(failed) - len(skipped)
    lines.append("")
    if failed:
        lines.append(f"FAILED: {len(failed)} of {len(report.checks)} checks: "
                     + ", ".join(f"{c.stage} ({c.point_class})" for c in failed)
                     + (f"; {len(skipped)} skipped" if skipped else ""))
    elif skipped:
        lines.append(f"NOT VALIDATED: {len(skipped)} of {len(report.checks)} checks skipped "
                     "(not checked, so not passed): "
                     + ", ".join(f"{c.stage} ({c.point_class})" for c in skipped)
                     + f"; the other {passed} passed")
    else:
        lines.append(f"all {passed} checks passed")
    return "\n".join(lines)
