"""The generated CMake snippet builds the controller into a user's project."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import example

from slmpcgen.codegen.emit import generate


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
@pytest.mark.parametrize("backend", ["active_set", "osqp"])
def test_cmake_snippet_builds_the_example(tmp_path: Path, backend: str) -> None:
    spec, _ = example("cartpole")
    folder = tmp_path / "generated" / spec.name
    generate(spec, folder, backend=backend)  # type: ignore[arg-type]
    (tmp_path / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.13)\nproject(firmware C)\n"
        f"include(${{CMAKE_CURRENT_LIST_DIR}}/generated/{spec.name}/{spec.name}.cmake)\n"
        f"add_executable(demo generated/{spec.name}/example_main.c)\n"
        f"target_link_libraries(demo PRIVATE {spec.name})\n")
    build = tmp_path / "build"
    for command in (["cmake", "-S", str(tmp_path), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release",
                     "-DCMAKE_C_FLAGS=-Werror"],
                    ["cmake", "--build", str(build), "-j", "2"]):
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert subprocess.run([str(build / "demo")], check=False).returncode == 0
