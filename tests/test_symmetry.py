"""Dihedral symmetry (a flip) and nearly axial parts: detection, sampling, metrics, build-db's choice."""

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from database.build import DatabaseConfig, choose_symmetry, sample_orientations
from database.sampling import detect_symmetry, so3_rotations
from registration.metrics import axis_error_deg, rotation_error_deg
from scanner.calibration import Calibration
from scanner.parts import Symmetry, hex_bolt

Z = np.array([0.0, 0.0, 1.0])


def hex_nut(width_across_flats=16.0, height=8.0, bore=8.5):
    corner = width_across_flats / math.sqrt(3)
    angles = math.pi / 6 + np.arange(6) * math.pi / 3
    hexagon = np.column_stack([corner * np.cos(angles), corner * np.sin(angles)])
    prism = trimesh.convex.convex_hull(np.vstack([np.column_stack([hexagon, np.full(6, z)])
                                                  for z in (-height / 2, height / 2)]))
    hole = trimesh.creation.cylinder(radius=bore / 2, height=2 * height, sections=48)
    return trimesh.boolean.difference([prism, hole], engine="manifold")


def test_a_hex_nut_is_six_fold_with_a_flip_through_a_corner_or_a_flat():
    symmetry = detect_symmetry(hex_nut())
    assert symmetry.order == 6 and symmetry.dihedral
    np.testing.assert_allclose(np.abs(symmetry.axis), Z, atol=1e-6)
    assert abs(symmetry.flip_axis @ symmetry.axis) < 1e-6
    # flip axes of the nut run through corners (30 + 60k deg) or flats (60k deg): a multiple of 30 deg
    angle = math.degrees(math.atan2(symmetry.flip_axis[1], symmetry.flip_axis[0])) % 30.0
    assert min(angle, 30.0 - angle) < 1e-3


def test_a_washer_is_axial_with_a_flip_and_a_bolt_has_no_flip():
    washer = trimesh.boolean.difference([trimesh.creation.cylinder(8.0, 1.6, sections=64),
                                         trimesh.creation.cylinder(4.2, 3.0, sections=64)], engine="manifold")
    assert detect_symmetry(washer).describe() == "axial with a flip"
    bolt = detect_symmetry(hex_bolt("M8", 16).mesh)
    assert bolt.order == 6 and not bolt.dihedral


def test_a_flip_halves_the_so3_sampling_and_the_grid():
    six, flipped = Symmetry(Z, 6), Symmetry(Z, 6, np.array([1.0, 0.0, 0.0]))
    full, half = so3_rotations(10, six), so3_rotations(10, flipped)
    assert abs(len(half) / len(full) - 0.5) < 0.02
    # every rotation of the full sampling is near one of the half, up to the flip
    equivalents = np.einsum("kij,sjl->ksil", half, flipped.rotations()).reshape(-1, 3, 3)
    for rotation in full[::7]:
        cosine = (np.einsum("ij,kij->k", rotation, equivalents) - 1) / 2
        assert math.degrees(np.arccos(np.clip(cosine.max(), -1, 1))) < 10.0
    axial = sample_orientations("grid", 10, Symmetry(Z, 0))
    axial_flip = sample_orientations("grid", 10, Symmetry(Z, 0, np.array([1.0, 0.0, 0.0])))
    assert len(axial) == 648 and len(axial_flip) == 324


def test_errors_of_a_flipped_part_are_taken_to_the_nearest_equivalent():
    flipped = Symmetry(Z, 6, np.array([1.0, 0.0, 0.0]))
    pose = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    upside_down = pose @ Rotation.from_rotvec([math.pi, 0, 0]).as_matrix()
    assert rotation_error_deg(upside_down, pose, flipped) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(upside_down, pose, Symmetry(Z, 6)) == pytest.approx(180.0, abs=1e-6)
    assert axis_error_deg(upside_down, pose, flipped) == pytest.approx(0.0, abs=1e-6)
    turned = pose @ Rotation.from_rotvec([0, 0, math.radians(60)]).as_matrix() @ \
        Rotation.from_rotvec([math.radians(3), 0, 0]).as_matrix()
    assert rotation_error_deg(turned, pose, flipped) == pytest.approx(3.0, abs=1e-6)
    assert len(flipped.rotations()) == 12 and flipped.size == 12


def test_symmetry_with_a_flip_round_trips_and_refuses_a_slanted_flip():
    symmetry = Symmetry(Z, 6, np.array([0.0, 2.0, 0.0]))
    assert Symmetry.from_dict(symmetry.to_dict()).to_dict() == {"axis": [0.0, 0.0, 1.0], "order": 6,
                                                                 "flip_axis": [0.0, 1.0, 0.0]}
    assert Symmetry.from_dict({"axis": [0, 0, 1], "order": 0}).flip_axis is None   # files before flips
    with pytest.raises(ValueError, match="perpendicular"):
        Symmetry(Z, 6, np.array([0.0, 1.0, 1.0]))


@pytest.mark.parametrize("mesh, round_", [(hex_bolt("M10", 30).mesh, True), (hex_nut(), False)])
def test_auto_samples_a_bolt_from_any_source_as_round_but_not_a_nut(mesh, round_):
    exact = detect_symmetry(mesh)
    symmetry, reason = choose_symmetry(mesh, exact, Calibration(), DatabaseConfig())
    assert symmetry.continuous == round_
    assert ("nearly axial" in reason) == round_
    if not round_:
        assert symmetry.order == 6 and symmetry.dihedral
    given, why = choose_symmetry(mesh, exact, Calibration(), DatabaseConfig(symmetry=Symmetry(Z, 1)))
    assert given.order == 1 and why == "given"


def test_build_db_parses_a_flip(tmp_path):
    from registration.cli import _parse_symmetry

    assert _parse_symmetry("6+flip", "0,0,1", None).to_dict()["flip_axis"] == [1.0, 0.0, 0.0]
    assert _parse_symmetry("axial+flip", "1,0,0", None).to_dict()["flip_axis"] == [0.0, 1.0, 0.0]
    from registration.cli import UserError

    with pytest.raises(UserError, match="auto, none, axial"):
        _parse_symmetry("none+flip", "0,0,1", None)


@pytest.mark.parametrize("name", ["bracket", "plate", "channel", "nut", "dowel", "bushing", "bolt", "washer"])
def test_build_db_finds_every_zoo_part_s_symmetry(name):
    from scanner.zoo import zoo_part

    part = zoo_part(name)
    exact = detect_symmetry(part.mesh)
    chosen, reason = choose_symmetry(part.mesh, exact, Calibration(), DatabaseConfig())
    assert chosen.describe() == part.symmetry.describe(), reason
    assert chosen.dihedral == part.symmetry.dihedral
    if name == "bolt":
        assert exact.order == 6 and "nearly axial" in reason
