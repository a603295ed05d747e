"""pytest plugin: validate generated controllers as part of a test run.

``pytest --slmpcgen MODEL.yaml`` (repeatable) builds the model's C controller into a temporary
folder, compiles it and adds one test item per stage and class of points, named
``MODEL.yaml::<stage>[<class>]`` (``-k qp``, ``-k near`` select), each running the check of
:mod:`slmpcgen.tools.validate` that ``slmpcgen validate`` runs, at the tolerances of the model's
precision (``codegen.precision``: a float32 model is judged at the float tolerances).
``--slmpcgen-points``, ``--slmpcgen-seed`` and ``--slmpcgen-tol STAGE=VALUE`` (repeatable) are
those of the command. A model with runtime parameters is checked in the rounds of the command:
``<stage>[<class>]`` at the model file's values, ``<stage>[<class>-p1]``, ``-p2`` at the seeded
draws in their ranges (the C given the values by ``set_parameters``, the reference by
``NumericModel.with_parameters``).

``--slmpcgen-generated DIR`` (repeatable, one per ``--slmpcgen``, in the same order) checks the
folder ``DIR`` instead of a fresh build: the very folder that will be flashed, as
``slmpcgen validate --generated DIR`` does. A folder that is not the build of the model file as
it is now (stale: generated from an earlier version of the file; or another model's folder;
see :func:`slmpcgen.tools.validate.folder_mismatch`) is not checked and is not rebuilt: every item
of
the model fails with the reason. A check that is skipped (nothing to compare it with) is
reported as skipped, not passed.

Registered through the ``pytest11`` entry point, so it is active wherever slmpcgen is
installed; without ``--slmpcgen`` it adds nothing and imports nothing of slmpcgen's.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from slmpcgen.tools.validate import StageCheck, Subject


@dataclass
class _Settings:
    models: dict[Path, str]  # resolved path -> as given (named so in messages)
    points: int
    seed: int
    tolerances: dict[str, float]
    generated: dict[Path, Path] = field(default_factory=dict)  # model -> its folder to check
    subjects: dict[Path, Subject | Exception] = field(default_factory=dict)


_SETTINGS = pytest.StashKey[_Settings]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("slmpcgen", "validate generated slmpcgen controllers")
    group.addoption("--slmpcgen", action="append", default=[], metavar="MODEL.yaml",
                    help="Validate the generated C controller of this model file, one test item "
                    "per stage and class of points (repeatable).")
    group.addoption("--slmpcgen-points", type=int, default=20, metavar="N",
                    help="Seeded points per class of points (default: 20).")
    group.addoption("--slmpcgen-seed", type=int, default=0, metavar="S",
                    help="Seed of the points (default: 0).")
    group.addoption("--slmpcgen-tol", action="append", default=[], metavar="STAGE=VALUE",
                    help="Override a stage's tolerance (repeatable).")
    group.addoption("--slmpcgen-generated", action="append", default=[], metavar="DIR",
                    help="Check this generated folder (the one to flash) instead of a fresh "
                    "build; one per --slmpcgen, in the same order (repeatable). A stale folder "
                    "or another model's fails every item of the model.")


def pytest_configure(config: pytest.Config) -> None:
    models: list[str] = config.getoption("slmpcgen")
    if not models:
        return
    from slmpcgen.tools.validate import ValidationUsageError, parse_tolerances

    try:
        tol = parse_tolerances(config.getoption("slmpcgen_tol"), "--slmpcgen-tol")
    except ValidationUsageError as exc:
        raise pytest.UsageError(str(exc)) from None
    points: int = config.getoption("slmpcgen_points")
    if points < 1:
        raise pytest.UsageError(f"--slmpcgen-points must be at least 1, got {points}")
    folders: list[str] = config.getoption("slmpcgen_generated")
    if folders and len(folders) != len(models):
        raise pytest.UsageError(f"--slmpcgen-generated: {len(folders)} folders for "
                                f"{len(models)} --slmpcgen models (one per model, in order)")
    paths: dict[Path, str] = {}
    generated: dict[Path, Path] = {}
    for i, model in enumerate(models):
        path = Path(model).resolve()
        if not path.is_file():
            raise pytest.UsageError(f"--slmpcgen {model}: no such model file")
        paths.setdefault(path, model)
        if folders:
            folder = Path(folders[i])
            if generated.setdefault(path, folder) != folder:
                raise pytest.UsageError(f"--slmpcgen {model}: given twice with different "
                                        "--slmpcgen-generated folders")
    config.stash[_SETTINGS] = _Settings(paths, points, config.getoption("slmpcgen_seed"), tol,
                                        generated)
    # Without paths on the command line pytest would collect its testpaths (or the whole
    # folder) too: a project's test suite, run by `pytest --slmpcgen MODEL` from its root. Then
    # the models are the only arguments; paths given explicitly are collected as well.
    sources = getattr(pytest.Config, "ArgsSource", None)  # pytest >= 7.4 says where args came from
    if sources is not None and config.args_source is not sources.ARGS:
        config.args.clear()
    # collected like a test file given on the command line (see pytest_collect_file)
    config.args.extend(str(p) for p in paths if str(p) not in config.args)


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    settings = parent.config.stash.get(_SETTINGS, None)
    if settings is None or file_path.resolve() not in settings.models:
        return None
    # pytest names a file outside the rootdir "" (then two models' items would clash)
    nodeid = os.path.relpath(file_path, parent.config.rootpath).replace(os.sep, "/")
    collector: ModelFile = ModelFile.from_parent(parent, path=file_path, nodeid=nodeid)
    return collector


class ModelFile(pytest.File):
    """A model file given with ``--slmpcgen``: its checks, built and compiled on first use."""

    def collect(self) -> Iterable[pytest.Item]:
        from slmpcgen.tools.validate import POINT_CLASSES, STAGES

        for index in range(self._parameter_rounds()):
            suffix = "" if index == 0 else f"-p{index}"
            for stage in STAGES:
                for point_class in POINT_CLASSES:
                    yield CheckItem.from_parent(self, name=f"{stage}[{point_class}{suffix}]",
                                                stage=stage, point_class=point_class,
                                                parameters=index)

    def _parameter_rounds(self) -> int:
        """The rounds of checks, as ``slmpcgen validate`` runs them: the model file's values of
        the runtime parameters, then each seeded draw in their ranges (one round without
        runtime parameters, or when the file does not load: its items report why)."""
        from slmpcgen.errors import SlmpcgenError
        from slmpcgen.model.spec import load_spec
        from slmpcgen.tools.validate.report import parameter_sets

        settings = self.config.stash[_SETTINGS]
        try:
            spec = load_spec(settings.models[self.path.resolve()])
        except SlmpcgenError:
            return 1
        return len(parameter_sets(spec, settings.seed))

    def subject(self, parameters: int = 0) -> Subject:
        """The compiled controller of this model (built once per session) with the runtime
        parameters of round ``parameters`` set, and the reference at the same values."""
        from slmpcgen.tools.validate import Subject
        from slmpcgen.tools.validate.report import parameter_sets

        settings = self.config.stash[_SETTINGS]
        key = self.path.resolve()
        if key not in settings.subjects:
            try:
                settings.subjects[key] = self._build()
            except Exception as exc:  # reported by every item of the model, built once
                settings.subjects[key] = exc
        found = settings.subjects[key]
        if isinstance(found, Exception):
            raise found
        values = parameter_sets(found.spec, settings.seed)[parameters]
        if not values:
            return found
        import numpy as np

        status = found.c.set_parameters(np.array(values))
        if status != "ok":
            raise RuntimeError(f"set_parameters refused the drawn values {values}: {status}")
        return Subject(found.spec, found.c, found.model.with_parameters(np.array(values)))

    def _build(self) -> Subject:
        from slmpcgen.codegen.emit import generate
        from slmpcgen.model.spec import load_spec
        from slmpcgen.native.loader import GeneratedController
        from slmpcgen.tools.validate import Subject, folder_mismatch

        settings = self.config.stash[_SETTINGS]
        spec = load_spec(settings.models[self.path.resolve()])
        folder = settings.generated.get(self.path.resolve())
        if folder is not None:
            mismatch = folder_mismatch(spec, folder)  # a missing folder raises, reported alike
            if mismatch is not None:
                raise FolderMismatch(("STALE: " if mismatch.stale else "WRONG FOLDER: ")
                                     + mismatch.message)
        tmp = Path(tempfile.mkdtemp(prefix="slmpcgen-pytest-"))
        self.config.add_cleanup(lambda: shutil.rmtree(tmp, ignore_errors=True))
        if folder is None:
            folder = tmp / spec.name
            generate(spec, folder)
        return Subject(spec, GeneratedController(folder, tmp / "build"))


class FolderMismatch(Exception):
    """The ``--slmpcgen-generated`` folder is not the build of the model file as it is now."""


class CheckFailed(Exception):
    """A stage check did not pass."""

    def __init__(self, check: StageCheck) -> None:
        super().__init__(check.stage)
        self.check = check


class CheckItem(pytest.Item):
    """One stage of one model at one class of points."""

    def __init__(self, *, stage: str, point_class: str, parameters: int = 0,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.stage = stage
        self.point_class = point_class
        self.parameters = parameters  # the round of runtime parameters (0: the file's values)

    def runtest(self) -> None:
        from slmpcgen.tools.validate import run_check, tolerances

        assert isinstance(self.parent, ModelFile)
        settings = self.config.stash[_SETTINGS]
        subject = self.parent.subject(self.parameters)
        check = run_check(subject, self.stage, self.point_class, settings.points,
                          settings.seed, tolerances(settings.tolerances, subject.real)[self.stage])
        if check.skipped:
            pytest.skip(check.skipped)
        self.user_properties.append(("max_rel", check.max_rel))
        if not check.passed:
            raise CheckFailed(check)

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException],
                     style: Any = None) -> str | Any:
        from slmpcgen.errors import SlmpcgenError

        if isinstance(excinfo.value, CheckFailed):
            c = excinfo.value.check
            lines = [f"{c.stage} at {c.points} {c.point_class} points: worst relative error "
                     f"{c.max_rel:.3g} > tolerance {c.tolerance:g} (worst absolute "
                     f"{c.max_abs:.3g}) at {c.where}" if c.max_rel > c.tolerance else
                     f"{c.stage} at {c.points} {c.point_class} points: worst relative error "
                     f"{c.max_rel:.3g} (tolerance {c.tolerance:g}) at {c.where}"]
            lines += [f"  {problem}" for problem in c.problems]
            return "\n".join(lines)
        if isinstance(excinfo.value, SlmpcgenError):
            return f"error: {excinfo.value}"
        if isinstance(excinfo.value, FolderMismatch):
            return f"{excinfo.value} (nothing checked)"
        return super().repr_failure(excinfo)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, self.name
