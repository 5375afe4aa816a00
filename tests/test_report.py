"""The benchmark reports' machine line: the pinned libraries' versions, and a version that is not the pinned one."""

from __future__ import annotations

from importlib.metadata import version

from benchmarks.report import machine_line, pinned_versions, pins


def test_the_machine_line_names_every_pinned_library():
    pinned = [name for name, _ in pins()]
    line = machine_line()
    assert "mujoco" in pinned and "numpy" in pinned
    for name in pinned:
        assert f"{name} " in line


def test_a_library_installed_at_another_version_than_its_pin_is_marked(tmp_path):
    constraints = tmp_path / "constraints.txt"
    numpy_version = version("numpy")
    constraints.write_text(f"# a comment\nnumpy=={numpy_version}\nscipy==0.0.1\nno-such-package-here==1.0\n")
    line = pinned_versions(constraints)
    assert line.startswith(f"numpy {numpy_version}, ")
    assert f"scipy {version('scipy')} (NOT the pinned 0.0.1)" in line
    assert "no-such-package-here not installed (NOT the pinned 1.0)" in line
