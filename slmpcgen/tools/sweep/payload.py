"""The generated controller as bytes: built once in the parent, loaded by every worker.

The parent generates the C folder and compiles it with cffi once (:func:`make_payload`); the
payload is a tar of the generated folder and the compiled extension. A worker (a Dask worker
process, local or on another machine: no shared path is needed) unpacks it once into a
temporary folder of its own and imports the extension, never compiling
(:func:`controller`); each run gets a fresh workspace, so a run does not depend on the runs the
worker did before. The extension is machine code for the parent's Python and platform: a
worker with another is refused with one line (every run of it is an error row saying so).
"""

from __future__ import annotations

import atexit
import hashlib
import io
import shutil
import sys
import sysconfig
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

from slmpcgen.errors import BuildError
from slmpcgen.native.loader import GeneratedController

EXTENSION_FOLDER = "extension"


@dataclass(frozen=True)
class ControllerPayload:
    """A generated folder and its compiled extension, as one tar."""

    data: bytes
    folder: str  # the generated folder's name inside the tar
    extension: str  # the extension's path inside the tar
    platform: str  # of the interpreter that built it: ``sysconfig.get_platform()`` + version
    digest: str  # sha256 of ``data``

    @property
    def size(self) -> int:
        return len(self.data)


def _platform() -> str:
    return f"{sysconfig.get_platform()} {sys.implementation.cache_tag}"


def make_payload(loaded: GeneratedController, folder: Path) -> ControllerPayload:
    """The payload of a controller loaded from ``folder`` (its extension: ``loaded.c.path``)."""
    buffer = io.BytesIO()
    extension = f"{EXTENSION_FOLDER}/{loaded.c.path.name}"
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for path in sorted(Path(folder).rglob("*")):
            if path.is_file():
                tar.add(path, arcname=f"{folder.name}/{path.relative_to(folder).as_posix()}",
                        recursive=False)
        tar.add(loaded.c.path, arcname=extension, recursive=False)
    data = buffer.getvalue()
    return ControllerPayload(data, folder.name, extension, _platform(),
                             hashlib.sha256(data).hexdigest())


#: Per process: the unpacked folder of each payload (by digest), removed at exit.
_UNPACKED: dict[str, Path] = {}


def _unpack(payload: ControllerPayload) -> Path:
    where = _UNPACKED.get(payload.digest)
    if where is None:
        if payload.platform != _platform():
            raise BuildError(f"the controller was compiled for {payload.platform}, this worker "
                             f"runs {_platform()}: run the workers on the parent's Python and "
                             "platform")
        where = Path(tempfile.mkdtemp(prefix="slmpcgen-sweep-"))
        atexit.register(shutil.rmtree, where, True)
        with tarfile.open(fileobj=io.BytesIO(payload.data), mode="r") as tar:
            for member in tar.getmembers():  # our own tar, but never write outside `where`
                target = (where / member.name).resolve()
                if not member.isfile() or where.resolve() not in target.parents:
                    raise BuildError(f"controller payload: unexpected member {member.name!r}")
            if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4 (and 3.10.12)
                tar.extractall(where, filter="data")
            else:  # pragma: no cover - older interpreters: the members were checked above
                tar.extractall(where)
        _UNPACKED[payload.digest] = where
    return where


def controller(payload: ControllerPayload) -> GeneratedController:
    """The payload's controller with a fresh workspace; unpacked and imported once per process
    (later calls reuse the imported extension)."""
    where = _unpack(payload)
    return GeneratedController(where / payload.folder, where / "build",
                               extension=where / payload.extension)
