"""Installing a staged set of files into an output folder, safely.

``slmpcgen build -o DIR`` renders everything (our templates and OSQP's code generation) into a
staging folder beside ``DIR`` (:func:`staging_folder`), then :func:`install` moves it in. The
rules, so that a build never deletes or overwrites what is not ours:

* ``DIR`` is written only when it does not exist, is empty, or carries our manifest
  (:data:`MANIFEST`: the relative path and sha256 of every file the last build wrote, sorted,
  no timestamps, so two builds give byte-identical folders);
* a file the build would write that exists and is not listed in the old manifest is the
  user's: the build refuses before changing anything;
* no symbolic link is ever followed: ``DIR`` itself, a subfolder (``osqp/``, ``osqp/src/``) or
  a file being a link is refused before anything is written; every operation goes through a
  directory descriptor opened with ``O_NOFOLLOW``, and each file is put in place with
  ``os.replace`` (atomic per file, replaces a name, never writes through it);
* files of the old manifest the new build does not produce (``osqp/...`` after switching to
  the active-set backend) are removed one by one, and a folder only when it is then empty (so
  the user's ``osqp/MY_NOTES.txt`` stays);
* the union of the old and new manifests is written before any file is replaced and the new
  one after, so an interrupted build never leaves a file a later build would take for the
  user's;
* two builds into one folder are serialized by an advisory lock (``flock`` on the folder's
  descriptor): the second installs after the first, into a folder that carries its manifest.

Every refusal is an :class:`OutputError`: one line naming the folder and the reason. POSIX only
(directory descriptors and ``flock``); the module imports anywhere.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

from slmpcgen.errors import SlmpcgenError, escaped
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES

#: The manifest every generated folder carries (at its top): JSON, what the build was (see
#: :mod:`slmpcgen.codegen.manifest`) and ``files``, the path and sha256 of every file it wrote.
MANIFEST = "slmpcgen.json"
#: The manifest of folders written by slmpcgen before 0.2 (``<sha256>  <path>`` lines): such a
#: folder is ours too; the next build replaces that file with :data:`MANIFEST`.
LEGACY_MANIFEST = ".slmpcgen-manifest"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
#: Characters user text may keep in a generated file (comments of C, Make and CMake alike).
SAFE_CHARACTERS = "A-Za-z0-9._+-"
_UNSAFE = re.compile(f"[^{SAFE_CHARACTERS}]")
_ENTRY = re.compile(r"^([0-9a-f]{64})  (\S+)$")
_COMPONENT = re.compile(r"^[A-Za-z0-9_+-][A-Za-z0-9._+-]*$")
_DIR_FLAGS = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0)
_READ_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0)


class OutputError(SlmpcgenError):
    """The output folder cannot be written (or must not be: it is not ours)."""


def safe_text(text: str) -> str:
    """``text`` with every character outside :data:`SAFE_CHARACTERS` replaced by ``_``: safe
    in a C comment (no ``*/``, no trigraph), a Make or CMake comment (no newline, no trailing
    backslash, no ``$``), and readable back by a regex that stops at a space."""
    return _UNSAFE.sub("_", text)




@dataclass(frozen=True)
class ManifestEntry:
    """One file a build wrote: its path relative to the folder (``/``-separated) and sha256."""

    path: str
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """The files a build wrote into a folder, sorted by path."""

    entries: tuple[ManifestEntry, ...]
    #: What the build was (generator, model, formulation, backend, precision, sizes), in the
    #: order it is written; empty for a legacy manifest.
    record: tuple[tuple[str, object], ...] = ()

    @property
    def paths(self) -> frozenset[str]:
        return frozenset(e.path for e in self.entries)

    def text(self) -> str:
        """The manifest file's content (deterministic: keys in a fixed order, files sorted)."""
        files = [{"path": e.path, "sha256": e.sha256} for e in self.entries]
        return json.dumps({**dict(self.record), "files": files}, indent=2) + "\n"

    def union(self, other: Manifest) -> Manifest:
        """Every path of either manifest (``other``'s sha256 where both list it), with
        ``other``'s record."""
        merged = {e.path: e for e in self.entries} | {e.path: e for e in other.entries}
        return Manifest(tuple(merged[p] for p in sorted(merged)), other.record)


def parse_manifest(text: str, folder: Path) -> Manifest:
    """Read a manifest file's ``text`` (of ``folder``); an entry that is not a safe relative
    path with its sha256 is refused (a manifest names what a build may replace or remove)."""
    bad = OutputError(f"{escaped(folder)}: {MANIFEST} is not the manifest slmpcgen build "
                      "writes (edited by hand?): restore it or choose an empty folder")
    try:
        data = json.loads(text)
    except ValueError:
        raise bad from None
    if not isinstance(data, dict) or not isinstance(data.get("files"), list):
        raise bad
    entries = []
    for entry in data["files"]:
        if not isinstance(entry, dict) or set(entry) != {"path", "sha256"}:
            raise bad
        path, digest = entry["path"], entry["sha256"]
        if not (isinstance(path, str) and isinstance(digest, str) and valid_relative(path)
                and _HEX64.match(digest)):
            raise bad
        entries.append(ManifestEntry(path, digest))
    record = tuple((k, v) for k, v in data.items() if k != "files")
    return Manifest(tuple(sorted(entries, key=lambda e: e.path)), record)


def parse_legacy_manifest(text: str, folder: Path) -> Manifest:
    """Read a :data:`LEGACY_MANIFEST` (``<sha256>  <path>`` lines, ``#`` comments)."""
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line or line.startswith("#"):
            continue
        match = _ENTRY.match(line)
        if match is None or not valid_relative(match.group(2)):
            raise OutputError(f"{escaped(folder)}: {LEGACY_MANIFEST} line {number} is not "
                              "'<sha256>  <relative path>' (edited by hand?): restore it or "
                              "choose an empty folder")
        entries.append(ManifestEntry(match.group(2), match.group(1)))
    return Manifest(tuple(sorted(entries, key=lambda e: e.path)))


def valid_relative(path: str) -> bool:
    """A ``/``-separated relative path of safe components (no ``.``, ``..`` or empty one)."""
    return all(_COMPONENT.match(part) and part not in (".", "..") for part in path.split("/"))


def manifest_of(root: Path, files: Sequence[str]) -> Manifest:
    """The manifest of ``files`` (relative to ``root``) as they are there."""
    return Manifest(tuple(ManifestEntry(f, _sha256((root / f).read_bytes()))
                          for f in sorted(files)))


@dataclass(frozen=True)
class Installed:
    """What :func:`install` did: the files now in the folder (in the order given) and the files
    of the previous build it removed."""

    folder: Path
    files: tuple[Path, ...]
    removed: tuple[Path, ...]


def check_target(folder: Path) -> None:
    """Refuse ``folder`` early (before rendering) when it cannot be ours: a link, not a
    folder, or not empty and without a manifest. Writes nothing; :func:`install` checks again
    under the lock, with the files."""
    target = _absolute(folder)
    try:
        info = os.lstat(target)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot read the output folder ({exc.strerror})") \
            from None
    if stat.S_ISLNK(info.st_mode):
        raise _link_error(folder, "")
    if not stat.S_ISDIR(info.st_mode):
        raise OutputError(f"{escaped(folder)}: exists and is not a folder")
    fd = _open_folder(folder, target)
    try:
        _read_manifest(fd, folder)
    finally:
        os.close(fd)


@contextmanager
def staging_folder(folder: Path) -> Iterator[Path]:
    """A new empty folder beside ``folder`` (same file system, so :func:`install` moves files
    with a rename), removed on leaving, whatever happens."""
    target = _absolute(folder)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.slmpcgen-", dir=target.parent))
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot create a staging folder beside it "
                          f"({exc.strerror})") from None
    try:
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def install(staged: Path, folder: Path, files: Sequence[str],
            record: Sequence[tuple[str, object]] = ()) -> Installed:
    """Move ``files`` (paths relative to ``staged``, ``/``-separated) into ``folder`` by the
    rules of this module, and write its manifest (with ``record``: what the build was).

    Raises
    ------
    OutputError
        ``folder`` or something in it is not ours, or cannot be written; nothing was changed
        when the refusal is about ownership or links.
    """
    names = tuple(files)
    for name in names:
        if not valid_relative(name) or name in (MANIFEST, LEGACY_MANIFEST):
            raise OutputError(f"{escaped(folder)}: slmpcgen would write the invalid file name "
                              f"{escaped(name)}")
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise OutputError(f"{escaped(folder)}: slmpcgen would write {twice[0]} twice")
    new = Manifest(manifest_of(staged, names).entries, tuple(record))
    target = _absolute(folder)
    try:
        os.mkdir(target)
    except FileExistsError:
        pass
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot create the output folder "
                          f"({exc.strerror})") from None
    fd = _open_folder(folder, target)
    try:
        _lock(fd, folder)
        old = _read_manifest(fd, folder)
        if old is None:
            old = Manifest(())
        for name in names:
            if _existing(fd, name, folder) and name not in old.paths:
                raise OutputError(f"{escaped(folder)}: {name} exists and was not written by "
                                  f"slmpcgen build (not in {MANIFEST}): move it away or "
                                  "choose another folder")
        stale = sorted(old.paths - new.paths)
        for name in stale:
            _existing(fd, name, folder)  # refuses links on the way
        # nothing changed so far; from here on every file this build touches is listed
        _write_manifest(fd, staged, old.union(new), folder)
        for name in names:
            _put(fd, staged / name, name, folder)
        removed = _remove(fd, stale, folder)
        _write_manifest(fd, staged, new, folder)
        if _existing(fd, LEGACY_MANIFEST, folder):  # replaced by the new manifest
            _remove(fd, [LEGACY_MANIFEST], folder)
    finally:
        os.close(fd)  # releases the lock
    return Installed(folder, tuple(folder / n for n in names), tuple(folder / n for n in removed))


# --------------------------------------------------------------------------- helpers


def _absolute(folder: Path) -> Path:
    """``folder`` made absolute, ``.`` and ``..`` resolved by name (so its parent is never the
    folder itself or inside it)."""
    return Path(os.path.abspath(folder))


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _link_error(folder: Path, name: str) -> OutputError:
    where = f"{escaped(folder)}: {name}" if name else escaped(folder)
    return OutputError(f"{where} is a symbolic link: slmpcgen build never writes through a "
                       "link (give the real folder, or remove the link)")


def _open_folder(folder: Path, target: Path) -> int:
    """The output folder's descriptor (``O_NOFOLLOW``: a link is refused)."""
    try:
        return os.open(target, _DIR_FLAGS)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR) and os.path.islink(target):
            raise _link_error(folder, "") from None
        if exc.errno == errno.ENOTDIR:
            raise OutputError(f"{escaped(folder)}: exists and is not a folder") from None
        raise OutputError(f"{escaped(folder)}: cannot open the output folder "
                          f"({exc.strerror})") from None


def _lock(fd: int, folder: Path) -> None:
    """Wait for the folder's exclusive advisory lock (released when ``fd`` is closed)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        raise OutputError(f"{escaped(folder)}: slmpcgen build needs a POSIX system to write "
                          "an output folder safely") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot lock the output folder "
                          f"({exc.strerror})") from None


def _read_manifest(fd: int, folder: Path) -> Manifest | None:
    """The folder's manifest; ``None`` when it has none and is empty; refused when it has none
    and holds anything."""
    for name, parse in ((MANIFEST, parse_manifest), (LEGACY_MANIFEST, parse_legacy_manifest)):
        try:
            info = os.stat(name, dir_fd=fd, follow_symlinks=False)
        except FileNotFoundError:
            continue
        if stat.S_ISLNK(info.st_mode):
            raise _link_error(folder, name)
        if not stat.S_ISREG(info.st_mode):
            raise OutputError(f"{escaped(folder)}: {name} is not a file")
        try:
            data = _read(fd, name)
        except OSError as exc:
            raise OutputError(f"{escaped(folder)}: cannot read {name} ({exc.strerror})") from None
        return parse(data.decode("utf-8", errors="replace"), folder)
    if os.listdir(fd):
        raise OutputError(f"{escaped(folder)}: not empty and not written by slmpcgen build "
                          f"(no {MANIFEST}); choose an empty folder")
    return None


def _read(fd: int, name: str) -> bytes:
    """The bytes of ``name`` in the folder ``fd``: at most :data:`MAX_GENERATED_FILE_BYTES`
    (a longer file is not our manifest: refused, not read whole)."""
    handle = os.open(name, _READ_FLAGS, dir_fd=fd)
    with os.fdopen(handle, "rb") as stream:
        data = stream.read(MAX_GENERATED_FILE_BYTES + 1)
    if len(data) > MAX_GENERATED_FILE_BYTES:
        raise OSError(errno.EFBIG, f"larger than the {MAX_GENERATED_FILE_BYTES} bytes a "
                      "manifest may have")
    return data


def _subfolder(fd: int, part: str, where: str, name: str, folder: Path,
               create: bool) -> int | None:
    """The descriptor of the subfolder ``part`` of ``fd`` (``where`` in the output folder, on
    the way to ``name``); ``None`` when it does not exist and ``create`` is false. A link or a
    file there is refused."""
    try:
        info = os.stat(part, dir_fd=fd, follow_symlinks=False)
    except FileNotFoundError:
        if not create:
            return None
        os.mkdir(part, dir_fd=fd)
        info = os.stat(part, dir_fd=fd, follow_symlinks=False)
    if stat.S_ISLNK(info.st_mode):
        raise _link_error(folder, where)
    if not stat.S_ISDIR(info.st_mode):
        raise OutputError(f"{escaped(folder)}: {where} is not a folder (slmpcgen build writes "
                          f"{name} there)")
    return os.open(part, _DIR_FLAGS, dir_fd=fd)


@contextmanager
def _parent(fd: int, name: str, folder: Path, create: bool) -> Iterator[int | None]:
    """The descriptor of the folder holding ``name`` (walked without following links)."""
    opened: list[int] = []
    try:
        current: int | None = fd
        parts = name.split("/")[:-1]
        for k, part in enumerate(parts):
            assert current is not None
            current = _subfolder(current, part, "/".join(parts[: k + 1]), name, folder, create)
            if current is None:
                break
            opened.append(current)
        yield current
    finally:
        for handle in opened:
            os.close(handle)


def _existing(fd: int, name: str, folder: Path) -> bool:
    """Whether the file ``name`` exists; a link on its way or at it, or a folder at it, is
    refused."""
    try:
        with _parent(fd, name, folder, create=False) as parent:
            if parent is None:
                return False
            leaf = name.rsplit("/", 1)[-1]
            try:
                info = os.stat(leaf, dir_fd=parent, follow_symlinks=False)
            except FileNotFoundError:
                return False
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot read {name} ({exc.strerror})") from None
    if stat.S_ISLNK(info.st_mode):
        raise _link_error(folder, name)
    if not stat.S_ISREG(info.st_mode):
        raise OutputError(f"{escaped(folder)}: {name} is not a regular file (slmpcgen build "
                          "would write a file there)")
    return True


def _put(fd: int, source: Path, name: str, folder: Path) -> None:
    """Replace ``name`` in the folder by the staged ``source`` (kept as it is when the bytes
    are the same, so ``make`` does not rebuild an unchanged file)."""
    leaf = name.rsplit("/", 1)[-1]
    try:
        with _parent(fd, name, folder, create=True) as parent:
            assert parent is not None
            data = source.read_bytes()
            with suppress(FileNotFoundError):
                if _read(parent, leaf) == data:
                    return
            try:
                os.replace(source, leaf, dst_dir_fd=parent)
            except OSError as exc:
                if exc.errno != errno.EXDEV:
                    raise
                _copy_in(parent, leaf, data)  # the folder is a mount point
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot write {name} ({exc.strerror})") from None


def _copy_in(parent: int, leaf: str, data: bytes) -> None:
    """Write ``data`` to a temporary name beside ``leaf``, then rename it over ``leaf``."""
    temporary = f".{leaf}.slmpcgen-tmp"
    with suppress(FileNotFoundError):
        os.unlink(temporary, dir_fd=parent)
    handle = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(
        os, "O_NOFOLLOW", 0), 0o666, dir_fd=parent)
    with os.fdopen(handle, "wb") as stream:
        stream.write(data)
    os.replace(temporary, leaf, src_dir_fd=parent, dst_dir_fd=parent)


def _write_manifest(fd: int, staged: Path, manifest: Manifest, folder: Path) -> None:
    source = staged / MANIFEST
    source.write_text(manifest.text(), encoding="utf-8")
    _put(fd, source, MANIFEST, folder)


def _remove(fd: int, names: Sequence[str], folder: Path) -> tuple[str, ...]:
    """Remove the files ``names`` (of the previous build), then each of their folders that is
    empty afterwards, deepest first; returns the files removed."""
    removed = []
    folders: set[str] = set()
    try:
        for name in names:
            with _parent(fd, name, folder, create=False) as parent:
                if parent is None:
                    continue
                with suppress(FileNotFoundError):
                    os.unlink(name.rsplit("/", 1)[-1], dir_fd=parent)
                    removed.append(name)
            parts = name.split("/")[:-1]
            folders.update("/".join(parts[:k]) for k in range(1, len(parts) + 1))
        for sub in sorted(folders, key=lambda s: (-s.count("/"), s)):
            with _parent(fd, sub, folder, create=False) as parent:
                if parent is None:
                    continue
                try:
                    os.rmdir(sub.rsplit("/", 1)[-1], dir_fd=parent)
                except OSError as exc:
                    if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOENT,
                                         errno.ENOTDIR):
                        raise
    except OSError as exc:
        raise OutputError(f"{escaped(folder)}: cannot remove a file of the previous build "
                          f"({exc.strerror})") from None
    return tuple(removed)
