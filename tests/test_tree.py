"""The view tree (database.tree): a tree of the templates, stored with the database and checked on load."""

import json
import zipfile

import numpy as np
import pytest

from database.build import DatabaseConfig, build_database
from database.store import TREE_KEY, DatabaseError, TemplateDatabase
from database.tree import TreeConfig, ViewTree, build_view_tree, view_features
from scanner.calibration import Calibration
from scanner.zoo import zoo_part


@pytest.fixture(scope="module")
def plate_db():
    """The zoo's plate (no symmetry) at a coarse SO(3) step: a few hundred distinct views."""
    part = zoo_part("plate")
    database = build_database(part.mesh, Calibration(), DatabaseConfig(step_deg=30), part_name=part.name)
    assert database.tree is None          # built when asked for, not with every database
    database.view_tree()
    return database


def leaves_under(tree: ViewTree, node: int) -> set[int]:
    order, start = tree.children()
    found, pending = set(), [node]
    while pending:
        n = pending.pop()
        if n < tree.templates:
            found.add(n)
        else:
            pending.extend(order[start[n + 1]:start[n + 2]].tolist())
    return found


def test_every_template_is_one_leaf_and_every_node_is_small(plate_db):
    tree = plate_db.tree
    k = len(plate_db)
    assert tree is not None and tree.templates == k
    order, start = tree.children()
    tops = order[start[0]:start[1]]
    covered = [leaves_under(tree, int(n)) for n in tops]
    assert sum(len(c) for c in covered) == k and set().union(*covered) == set(range(k))
    children = np.diff(start)[1:]
    assert children.max() <= TreeConfig().branching           # the plate has no identical views to gather
    inner = np.arange(k, len(tree))
    assert np.all(children[inner] >= 2)                         # no inner node stands for a single template
    # an inner node's medoid is one of its own templates
    for node in inner[:: max(1, len(inner) // 25)]:
        assert tree.medoid[node - k] in leaves_under(tree, int(node))
    assert 2 <= tree.depth() <= 2 + int(np.ceil(np.log(k) / np.log(2)))


def test_siblings_look_more_alike_than_strangers(plate_db):
    """The point of the tree: templates under one lowest node are closer in view than templates picked at random."""
    tree = plate_db.tree
    features = view_features(plate_db.templates)
    k = tree.templates
    parents = tree.parent[:k]
    sibling, rng = [], np.random.default_rng(0)
    for p in np.unique(parents[parents >= 0]):
        members = np.flatnonzero(parents == p)
        if len(members) >= 2:
            sibling.append(np.linalg.norm(features[members[0]] - features[members[1]]))
    random_pairs = rng.integers(0, k, size=(200, 2))
    stranger = np.linalg.norm(features[random_pairs[:, 0]] - features[random_pairs[:, 1]], axis=1)
    assert np.median(sibling) < 0.5 * np.median(stranger)


def test_the_tree_is_the_same_on_every_build(plate_db):
    features = view_features(plate_db.templates)
    again = build_view_tree(features)
    np.testing.assert_array_equal(again.parent, plate_db.tree.parent)
    np.testing.assert_array_equal(again.medoid, plate_db.tree.medoid)


def test_identical_views_are_gathered_under_one_node():
    features = np.repeat(np.eye(3, dtype=np.float32), 20, axis=0)   # three views, each twenty times
    tree = build_view_tree(features, TreeConfig(branching=4))
    groups = [set(np.flatnonzero(tree.parent[:60] == p)) for p in np.unique(tree.parent[:60])]
    assert sorted(map(len, groups)) == [20, 20, 20]
    assert all(len({i // 20 for i in g}) == 1 for g in groups)


def test_tree_round_trips_through_the_file(plate_db, tmp_path):
    path = plate_db.save(tmp_path / "plate.npz")
    loaded = TemplateDatabase.load(path)
    np.testing.assert_array_equal(loaded.tree.parent, plate_db.tree.parent)
    np.testing.assert_array_equal(loaded.tree.medoid, plate_db.tree.medoid)
    assert TREE_KEY not in loaded.header


def rewrite(path, out, change):
    """Copy the database file `path` to `out` with `change(members)` applied to its {name: array} members."""
    with np.load(path) as data:
        members = {name: data[name] for name in data.files}
    change(members)
    with open(out, "wb") as handle:
        np.savez(handle, **members)
    return out


def test_a_changed_tree_is_refused(plate_db, tmp_path):
    path = plate_db.save(tmp_path / "plate.npz")

    def swap_medoids(members):
        members["tree_medoid"] = members["tree_medoid"][::-1].copy()

    bad = rewrite(path, tmp_path / "swapped.npz", swap_medoids)
    with pytest.raises(DatabaseError, match=r"swapped\.npz: the view tree does not match its checksum"):
        TemplateDatabase.load(bad)

    def drop_one(members):
        del members["tree_parent"]

    bad = rewrite(path, tmp_path / "half.npz", drop_one)
    with pytest.raises(DatabaseError, match=r"half\.npz: the view tree is incomplete"):
        TemplateDatabase.load(bad)


def test_a_file_from_before_the_tree_still_loads_and_gets_its_tree(plate_db, tmp_path):
    """A database saved without a tree (as binpick wrote them before it) has the same checksum rules and loads."""
    before = TemplateDatabase(plate_db.rotations, plate_db.templates, plate_db.origin_px, plate_db.origin_z,
                              plate_db.mesh_vertices, plate_db.mesh_faces, plate_db.calibration, plate_db.header)
    path = before.save(tmp_path / "before.npz")
    assert "tree_parent.npy" not in zipfile.ZipFile(path).namelist()
    loaded = TemplateDatabase.load(path)
    assert loaded.tree is None
    tree = loaded.view_tree()
    np.testing.assert_array_equal(tree.parent, plate_db.tree.parent)
    np.testing.assert_array_equal(tree.medoid, plate_db.tree.medoid)
