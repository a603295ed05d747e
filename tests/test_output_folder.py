"""``slmpcgen build -o DIR`` (issue 18, code execution and data loss): the user's text reaches
no generated file raw, and a build never deletes, overwrites or writes through what is not
ours (slmpcgen/codegen/output.py: staging folder, manifest, lock)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner, Result
from conftest import EXAMPLES, ROOT

from slmpcgen.cli import main
from slmpcgen.codegen.emit import folder_digest, generate
from slmpcgen.codegen.manifest import mismatch, read_build
from slmpcgen.codegen.output import LEGACY_MANIFEST, MANIFEST, parse_manifest, safe_text
from slmpcgen.model.spec import load_spec

CARTPOLE = EXAMPLES / "cartpole.yaml"
#: Model file names that run a command in the old Makefile (make evaluates $(shell ...) in any
#: line) or in the old CMake snippet (each file only parses with its own piece), with more
#: comment-breaking characters (a trailing backslash continues a Make comment, ``*`` and ``?``
#: near a C comment's end). ``*/`` itself cannot be in a file name (``/`` separates folders):
#: test_safe_text checks it.
INJECTED = {
    "make": "m\n$(shell touch MAKE_RAN)\n* int x; ??=\\\n#.yaml",
    "cmake": "m\nexecute_process(COMMAND touch CMAKE_RAN)\n#.yaml",
}
MARKERS = ("MAKE_RAN", "CMAKE_RAN")


def _no_cross_build(monkeypatch: pytest.MonkeyPatch) -> None:
    """``slmpcgen build`` without its Cortex-M4F measurement (seconds, and not the point)."""
    monkeypatch.setattr("slmpcgen.native.crossbuild.find_compiler", lambda: None)


def _build(*args: str) -> Result:
    return CliRunner().invoke(main, ["build", *args])


def _snapshot(root: Path) -> dict[str, tuple[str, bytes]]:
    """Everything under ``root`` without following links: kind and bytes (a link's target)."""
    seen: dict[str, tuple[str, bytes]] = {}
    for top, dirs, files in os.walk(root, followlinks=False):
        for name in dirs + files:
            path = Path(top) / name
            rel = str(path.relative_to(root))
            if path.is_symlink():
                seen[rel] = ("link", os.readlink(path).encode())
            elif path.is_dir():
                seen[rel] = ("dir", b"")
            else:
                seen[rel] = ("file", path.read_bytes())
    return seen


def _make(folder: Path) -> None:
    done = subprocess.run(["make", "-j2"], cwd=folder, capture_output=True, text=True,
                          check=False)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert subprocess.run([str(folder / "example_main")], check=False).returncode == 0


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- user text


def test_safe_text_keeps_no_character_that_ends_a_comment_or_starts_a_command() -> None:
    text = safe_text("a*/b\\\n$(shell x)\r#[[ c ]]??/é")
    assert set(text) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._+-")
    assert safe_text("vsa_reaction-wheel+2.yaml") == "vsa_reaction-wheel+2.yaml"


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
@pytest.mark.parametrize("tool", list(INJECTED))
def test_model_file_name_runs_nothing_in_make_or_cmake(tmp_path: Path, tool: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    model = tmp_path / INJECTED[tool]
    shutil.copyfile(CARTPOLE, model)
    folder = tmp_path / "generated" / "cartpole"
    _no_cross_build(monkeypatch)
    result = _build(str(model), "-o", str(folder))
    assert result.exit_code == 0, result.output
    made = subprocess.run(["make", "-j2"], cwd=folder, capture_output=True, text=True,
                          check=False)  # the default target: the library and the example
    configured = None
    if shutil.which("cmake") is not None:
        (tmp_path / "CMakeLists.txt").write_text(
            "cmake_minimum_required(VERSION 3.13)\nproject(firmware C)\n"
            "include(${CMAKE_CURRENT_LIST_DIR}/generated/cartpole/cartpole.cmake)\n")
        configured = subprocess.run(["cmake", "-S", str(tmp_path), "-B", str(tmp_path / "b")],
                                    cwd=tmp_path, capture_output=True, text=True, check=False)
    for marker in MARKERS:  # nothing ran
        assert not list(tmp_path.rglob(marker)), marker
        assert not Path(marker).exists(), marker
    # and both still work: make builds with -Werror, the example runs, cmake configures
    assert made.returncode == 0, made.stdout[-2000:] + made.stderr[-2000:]
    assert subprocess.run([str(folder / "example_main")], check=False).returncode == 0
    assert configured is None or configured.returncode == 0, \
        configured.stdout[-2000:] + configured.stderr[-2000:]
    for path in folder.iterdir():
        if path.is_file() and path.suffix in ("", ".c", ".h", ".cmake"):
            text = path.read_text(errors="replace")
            assert "$(shell" not in text and "execute_process(COM" not in text, path.name
    # the banners still name the (reduced) file and its sha256, and the manifest says the
    # folder is the build of this very file
    spec = load_spec(model)
    for name in ("Makefile", "cartpole.cmake", "cartpole.h"):
        head = (folder / name).read_text()[:2000]
        assert f"from {safe_text(INJECTED[tool])} (sha256 {spec.sha256})" in head, name
    assert mismatch(spec, folder) is None
    assert "replaced by _" in (folder / "Makefile").read_text().splitlines()[0]


# --------------------------------------------------------------------------- the folder


def _users_notes(root: Path, folder: Path) -> None:
    (folder / "osqp").mkdir(parents=True)
    (folder / "osqp" / "MY_NOTES.txt").write_text("my notes\n")


def _users_makefile(root: Path, folder: Path) -> None:
    folder.mkdir()
    (folder / "Makefile").write_text("all:\n\techo mine\n")


def _users_example(root: Path, folder: Path) -> None:
    folder.mkdir()
    (folder / "example_main.c").write_text("int main(void) { return 0; }\n")


def _foreign(root: Path, folder: Path) -> None:
    """A stand-in for ``-o /``: a folder of someone else's, with an osqp/ of its own."""
    for rel in ("etc/passwd", "osqp/keep.c", "bin/tool", "cartpole.h"):
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_text(f"{rel}\n")


def _makefile_link(root: Path, folder: Path) -> None:
    """Our folder whose Makefile became a link to a file outside."""
    generate(load_spec(CARTPOLE), folder)
    (root / "outside.txt").write_text("not yours\n")
    (folder / "Makefile").unlink()
    (folder / "Makefile").symlink_to(root / "outside.txt")


def _folder_link(root: Path, folder: Path) -> None:
    (root / "real").mkdir()
    folder.symlink_to(root / "real", target_is_directory=True)


def _osqp_link(root: Path, folder: Path) -> None:
    """Our osqp build whose osqp/ became a link to a folder elsewhere."""
    generate(load_spec(CARTPOLE), folder, backend="osqp")
    (folder / "osqp").rename(root / "elsewhere")
    (folder / "osqp").symlink_to(root / "elsewhere", target_is_directory=True)


def _users_file_in_ours(root: Path, folder: Path) -> None:
    """Our active-set folder with the user's osqp/LICENSE, which an osqp build would write."""
    generate(load_spec(CARTPOLE), folder, backend="active_set")
    (folder / "osqp").mkdir()
    (folder / "osqp" / "LICENSE").write_text("my license\n")


REFUSED: dict[str, tuple[Callable[[Path, Path], None], tuple[str, ...], str]] = {
    "notes": (_users_notes, (), "not empty and not written by slmpcgen build (no "
              "slmpcgen.json); choose an empty folder"),
    "makefile": (_users_makefile, (), "not empty and not written by slmpcgen build"),
    "example_main": (_users_example, (), "not empty and not written by slmpcgen build"),
    "foreign": (_foreign, (), "not empty and not written by slmpcgen build"),
    "makefile_link": (_makefile_link, (), "Makefile is a symbolic link"),
    "folder_link": (_folder_link, (), "out is a symbolic link"),
    "osqp_link": (_osqp_link, ("--backend", "active_set"), "osqp is a symbolic link"),
    "osqp_link_osqp": (_osqp_link, ("--backend", "osqp"), "osqp is a symbolic link"),
    "users_license": (_users_file_in_ours, ("--backend", "osqp"),
                      "osqp/LICENSE exists and was not written by slmpcgen build"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_folder_not_ours_is_refused_in_one_line_and_left_as_it_was(
        tmp_path: Path, case: str) -> None:
    setup, args, reason = REFUSED[case]
    root = tmp_path / "root"
    root.mkdir()
    folder = root / "out"
    setup(root, folder)
    before = _snapshot(root)
    result = _build(str(CARTPOLE), "-o", str(folder), *args)
    assert result.exit_code == 2, result.output
    assert result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith(f"error: {folder}"), result.stderr
    assert reason in result.stderr, result.stderr
    assert _snapshot(root) == before  # byte for byte, links included, no staging left


def test_rebuilding_our_folder_removes_our_files_only(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """osqp -> active_set removes OSQP's files (ours) and keeps the user's notes and build
    products; back to osqp, the folder is a fresh osqp build plus the notes."""
    _no_cross_build(monkeypatch)
    spec = load_spec(CARTPOLE)
    folder = tmp_path / "out"
    generate(spec, folder, backend="osqp")
    (folder / "osqp" / "MY_NOTES.txt").write_text("my notes\n")
    (folder / "osqp" / "src" / "mine.o").write_bytes(b"\x7fELF")
    result = _build(str(CARTPOLE), "-o", str(folder), "--backend", "active_set")
    assert result.exit_code == 0, result.output
    assert "removed 43 files of the folder's previous build" in result.output
    generate(spec, tmp_path / "fresh_as", backend="active_set")
    generate(spec, tmp_path / "fresh_osqp", backend="osqp")
    mine = {"osqp/MY_NOTES.txt": b"my notes\n", "osqp/src/mine.o": b"\x7fELF"}
    assert _files(folder) == {**_files(tmp_path / "fresh_as"), **mine}
    assert sorted(p.name for p in (folder / "osqp").iterdir()) == ["MY_NOTES.txt", "src"]
    result = _build(str(CARTPOLE), "-o", str(folder), "--backend", "osqp")
    assert result.exit_code == 0, result.output
    assert _files(folder) == {**_files(tmp_path / "fresh_osqp"), **mine}


_CLI = ("import sys, slmpcgen.native.crossbuild as c; c.find_compiler = lambda: None; "
        "from slmpcgen.cli import main; main(sys.argv[1:])")


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_two_builds_into_one_folder_at_once(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    command = [sys.executable, "-c", _CLI, "build", str(CARTPOLE), "-o", str(folder),
               "--backend", "osqp"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    builds = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=ROOT, env=env) for _ in range(2)]
    outcomes = [(b.wait(timeout=300), *b.communicate()) for b in builds]
    for code, out, err in outcomes:
        assert "Traceback" not in err, err
        assert code == 0 or (code == 2 and err.count("\n") == 1 and err.startswith("error:")), \
            (code, out, err)
    assert any(code == 0 for code, _, _ in outcomes), outcomes
    assert parse_manifest((folder / MANIFEST).read_text(), folder).paths
    generate(load_spec(CARTPOLE), tmp_path / "fresh", backend="osqp")
    assert folder_digest(folder) == folder_digest(tmp_path / "fresh")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fresh", "out"]  # no staging left
    _make(folder)


def test_model_named_like_a_generated_file_is_refused(tmp_path: Path) -> None:
    model = tmp_path / "clash.yaml"
    model.write_text(CARTPOLE.read_text().replace("name: cartpole", "name: example_main"))
    for args in (["check", str(model)], ["build", str(model), "-o", str(tmp_path / "out")]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 2, result.output
        assert result.stderr.count("\n") == 1, result.stderr
        assert result.stderr.startswith(f"error: {model}: name: 'example_main' would give "
                                         "two files of the generated folder the name "
                                         "example_main.c"), result.stderr
    assert not (tmp_path / "out").exists()


def test_model_name_clashing_with_osqp_is_refused_before_anything_is_written(
        tmp_path: Path) -> None:
    model = tmp_path / "c.yaml"
    text = CARTPOLE.read_text().replace("name: cartpole", "name: c")
    model.write_text(text)
    result = _build(str(model), "-o", str(tmp_path / "out"), "--backend", "osqp")
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith(f"error: {model}: name: 'c' clashes with OSQP's symbol c_")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]
    model.write_text(text + "solver: {backend: osqp}\n")  # the model file's own backend
    result = CliRunner().invoke(main, ["check", str(model)])
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith(f"error: {model}: name: 'c' clashes with OSQP's symbol c_")


def test_two_builds_give_byte_identical_folders_with_a_manifest(tmp_path: Path) -> None:
    spec = load_spec(CARTPOLE)
    first = generate(spec, tmp_path / "a" / "cartpole")
    mtimes = {p: p.stat().st_mtime_ns for p in first.files}
    again = generate(spec, tmp_path / "a" / "cartpole")
    generate(spec, tmp_path / "b" / "cartpole")
    assert folder_digest(tmp_path / "a" / "cartpole") == folder_digest(tmp_path / "b" / "cartpole")
    assert again.files == first.files and all(p.is_file() for p in again.files)
    # an unchanged file is left as it is (make does not rebuild it)
    assert {p: p.stat().st_mtime_ns for p in again.files} == mtimes
    manifest = parse_manifest((tmp_path / "a" / "cartpole" / MANIFEST).read_text(),
                              tmp_path / "a" / "cartpole")
    assert sorted(manifest.paths) == sorted(str(p.relative_to(first.folder))
                                            for p in first.files)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["cartpole"]


def test_manifest_records_the_build_and_is_the_one_staleness_rule(tmp_path: Path) -> None:
    """slmpcgen.json says what the build was (read back by read_build, never from the C); a
    folder is the current build of its model file until the model file changes."""
    spec = load_spec(CARTPOLE)
    folder = tmp_path / "cartpole"
    made = generate(spec, folder, real="float", backend="osqp", mode="ltv")
    built = read_build(folder)
    assert (built.prefix, built.backend, built.formulation, built.mode, built.real,
            built.precision) == ("cartpole", "osqp", "condensed_ltv", "ltv", "float", "float32")
    assert built.model_sha256 == spec.sha256
    assert built.size("workspace_bytes") == made.workspace_bytes
    assert built.size("solver_bytes") == made.solver_bytes > 0
    assert ("osqp/src/auxil.c", "-Wno-parentheses -fsingle-precision-constant") in built.sources
    assert mismatch(spec, folder) is None
    header = folder / "cartpole.h"  # a hand edit is validate's to judge, not staleness
    header.write_text(header.read_text() + "/* edited */\n")
    assert mismatch(spec, folder) is None
    edited = tmp_path / "cartpole.yaml"
    edited.write_text(CARTPOLE.read_text() + "\n# a comment changes the sha256\n")
    found = mismatch(load_spec(edited), folder)
    assert found is not None and found.stale and "generated from a model file with sha256" \
        in found.message


def test_folder_of_an_earlier_slmpcgen_is_ours_and_migrated(tmp_path: Path) -> None:
    """A folder that carries the manifest of slmpcgen before 0.2 (.slmpcgen-manifest,
    sha256sum lines) is rebuilt in place: its files are ours, the old manifest is replaced."""
    spec = load_spec(CARTPOLE)
    folder = tmp_path / "cartpole"
    generate(spec, folder)
    listed = read_build(folder).files
    (folder / MANIFEST).unlink()
    (folder / LEGACY_MANIFEST).write_text(
        "# slmpcgen build: the files it wrote\n"
        + "".join(f"{digest}  {path}\n" for path, digest in listed))
    again = generate(spec, folder)
    assert not (folder / LEGACY_MANIFEST).exists()
    assert read_build(folder).files == listed and again.removed == ()
