import logging

import numpy as np
import pytest
import trimesh

from scanner import parts
from scanner.parts import convex_pieces, hex_bolt, part_from_name


def test_bundled_bolt_has_iso_4017_m8_dimensions(bolt):
    mesh = bolt.mesh
    assert mesh.is_watertight and mesh.is_volume
    lo, hi = mesh.bounds
    assert hi[0] - lo[0] == pytest.approx(13.0, abs=1e-6)                # across flats
    assert hi[1] - lo[1] == pytest.approx(13.0 / np.cos(np.pi / 6), abs=1e-6)  # across corners
    assert hi[2] - lo[2] == pytest.approx(16.0 + 5.3, abs=1e-6)          # shank + head
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-6)          # origin at the centre of mass
    head_face = lo[2] + 16.0
    shank = mesh.vertices[mesh.vertices[:, 2] < head_face - 1e-6]
    radii = np.linalg.norm(shank[:, :2], axis=1)
    assert radii.max() == pytest.approx(4.0, abs=1e-6)
    tip = shank[np.isclose(shank[:, 2], lo[2])]
    assert np.linalg.norm(tip[:, :2], axis=1).max() < 4.0 - 1.0           # chamfered end
    # steel M8x16: about 12 g
    assert mesh.volume * bolt.density_kg_per_mm3 * 1e3 == pytest.approx(12.2, abs=0.5)


def test_bolt_is_made_of_two_convex_pieces_that_make_up_its_volume(bolt):
    assert len(bolt.pieces) == 2 and all(p.is_convex for p in bolt.pieces)
    assert sum(p.volume for p in bolt.pieces) == pytest.approx(bolt.mesh.volume, rel=1e-3)


def test_generator_is_parametric_in_size_and_length():
    m6 = hex_bolt("M6", 30).mesh
    lo, hi = m6.bounds
    assert hi[0] - lo[0] == pytest.approx(10.0, abs=1e-6)
    assert hi[2] - lo[2] == pytest.approx(30.0 + 4.0, abs=1e-6)
    assert part_from_name("M6x30").mesh.volume == pytest.approx(m6.volume)
    with pytest.raises(ValueError, match="M7"):
        hex_bolt("M7", 10)
    with pytest.raises(ValueError, match="length"):
        hex_bolt("M8", 0)


def l_shape():
    a = trimesh.creation.box((30, 10, 10))
    b = trimesh.creation.box((10, 30, 10))
    b.apply_translation((10, 10, 0))
    return trimesh.boolean.union([a, b], engine="manifold")


def test_other_meshes_are_decomposed_into_convex_pieces():
    pieces = convex_pieces(l_shape())
    assert len(pieces) >= 2 and all(p.is_convex for p in pieces)
    assert sum(p.volume for p in pieces) == pytest.approx(l_shape().volume, rel=0.1)


def test_failed_decomposition_falls_back_to_the_hull_and_says_so(monkeypatch, caplog):
    import coacd

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(coacd, "run_coacd", broken)
    with caplog.at_level(logging.WARNING, logger=parts.__name__):
        pieces = convex_pieces(l_shape())
    assert len(pieces) == 1 and pieces[0].volume == pytest.approx(l_shape().convex_hull.volume)
    assert "convex hull" in caplog.text and "boom" in caplog.text
