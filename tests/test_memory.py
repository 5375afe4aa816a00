"""Memory: the step build-db chooses, the budget it keeps to, and a coarse search in bounded blocks."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from database.budget import MAX_AUTO_STEP_DEG, THESIS_STEP_DEG, DatabaseBudget, count_orientations, pixel_step_deg
from database.build import DatabaseConfig, build_database, sample_orientations
from database.render import lowest_z
from database.store import DatabaseError
from registration.cli import main
from registration.locate import LocateConfig, Locator
from registration.rough import RoughConfig, SearchWindow, TemplateIndex, coarse_search, coarse_templates, search_reach
from scanner.calibration import Calibration
from scanner.ivc3d import IVC3DConfig
from scanner.parts import Symmetry
from scanner.scene import SceneConfig, scan_pile
from scanner.spikes import SpikeConfig, remove_spikes

FLOOR_MM = 10.0


class Planned(Exception):
    """Raised by a build's check to stop it once the plan is known."""


def plan_of(mesh, config: DatabaseConfig, calibration: Calibration | None = None):
    """The plan `build_database` makes for `mesh`, without rendering the database."""
    def stop(plan):
        raise Planned(plan)

    with pytest.raises(Planned) as info:
        build_database(mesh, calibration or Calibration(), config, check=stop)
    return info.value.args[0]


@pytest.fixture(scope="module")
def bracket():
    """An angle bracket without symmetry: legs of 30 x 16 x 2 and 20 x 16 x 2 mm, origin at its centre of mass."""
    base = trimesh.creation.box((30.0, 16.0, 2.0))
    base.apply_translation((0.0, 0.0, 1.0))
    leg = trimesh.creation.box((2.0, 16.0, 20.0))
    leg.apply_translation((-14.0, 0.0, 10.0))
    mesh = base.union(leg)
    mesh.apply_translation(-mesh.center_mass)
    return mesh


# --------------------------------------------------------------------------- the step build-db chooses
def test_auto_step_of_a_bracket_fits_the_budget(bracket):
    plan = plan_of(bracket, DatabaseConfig())
    budget = plan.budget
    assert plan.step.automatic and THESIS_STEP_DEG < plan.step.step_deg <= MAX_AUTO_STEP_DEG
    assert not plan.problems()
    assert plan.file_bytes <= budget.file_bytes and plan.locate_bytes <= budget.locate_limit()
    assert plan.rays <= budget.build_rays
    assert "budget" in plan.step.reason and f"{plan.step.step_deg:g} deg" in plan.step.reason
    # half a degree finer would have been over the budget (the rays, for this part)
    finer = count_orientations("so3", plan.step.step_deg - 0.5, Symmetry()) / plan.templates
    assert plan.rays * finer > budget.build_rays


def test_a_smaller_budget_chooses_a_coarser_step(bracket):
    def plan_within(file_bytes):
        return plan_of(bracket, DatabaseConfig(symmetry=Symmetry(), budget=DatabaseBudget(file_bytes=file_bytes)))

    larger, smaller = plan_within(20 * 10**6), plan_within(5 * 10**6)
    assert smaller.step.step_deg > larger.step.step_deg > 10.5
    assert smaller.file_bytes <= 5 * 10**6 < larger.file_bytes <= 20 * 10**6
    assert not smaller.problems() and not larger.problems()


@pytest.mark.parametrize("sampling, symmetry", [
    ("grid", Symmetry(np.array([0.0, 0.0, 1.0]), 0)),
    ("grid", Symmetry(np.array([0.0, 0.0, 1.0]), 0, np.array([1.0, 0.0, 0.0]))),
    ("so3", Symmetry()),
    ("so3", Symmetry(np.array([0.0, 0.0, 1.0]), 6)),
    ("so3", Symmetry(np.array([0.0, 0.0, 1.0]), 6, np.array([1.0, 0.0, 0.0]))),
    ("so3", Symmetry(np.array([1.0, 0.0, 0.0]), 0)),
], ids=["grid", "grid+flip", "none", "6-fold", "6-fold+flip", "axial-x"])
@pytest.mark.parametrize("step", [12.0, 17.5, 30.0])
def test_templates_are_counted_without_sampling_them(sampling, symmetry, step):
    assert count_orientations(sampling, step, symmetry) == len(sample_orientations(sampling, step, symmetry))


def test_the_pixel_step_is_one_pixel_at_the_rim():
    assert math.radians(pixel_step_deg(10.0, 0.5)) == pytest.approx(math.atan(0.05))
    # a part so small that a pixel at its rim is more than the thesis's step: the pixel rules
    tiny = trimesh.creation.box((4.0, 3.0, 2.0))
    plan = plan_of(tiny, DatabaseConfig(symmetry=None))
    radius = float(np.linalg.norm(tiny.vertices, axis=1).max())
    assert plan.step.step_deg == pytest.approx(math.ceil(pixel_step_deg(radius, 0.5) * 10) / 10)
    assert plan.step.step_deg > THESIS_STEP_DEG and "pixel" in plan.step.reason


def test_a_given_step_over_the_budget_is_a_problem_naming_the_limit(bolt):
    config = DatabaseConfig(step_deg=10.0, symmetry=bolt.symmetry, budget=DatabaseBudget(file_bytes=10**5))
    plan = plan_of(bolt.mesh, config)
    assert plan.step.step_deg == 10.0 and not plan.step.automatic
    assert plan.templates == 648
    [problem] = plan.problems()
    assert "file would be about" in problem and "100 kB limit" in problem


def test_build_db_says_what_it_chose_before_it_builds(tmp_path):
    out = tmp_path / "bolt.npz"
    result = CliRunner().invoke(main, ["build-db", "-o", str(out), "--step", "30"])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("build-db: ") and "30 deg as given" in lines[0]
    assert "72 templates of 61 x 61 px: file about" in lines[1] and "locate about" in lines[1]
    assert out.is_file()


def test_build_db_step_typo_asks_for_force_with_count_and_memory(tmp_path):
    out = tmp_path / "typo.npz"
    result = CliRunner().invoke(main, ["build-db", "-o", str(out), "--step", "0.5"])
    assert result.exit_code == 2, result.output
    [line] = result.stderr.strip().splitlines()
    assert line.startswith("binpick: error: ")
    assert "259200 templates at 0.5 deg" in line       # 720 x 360 on the thesis's grid
    assert "finer than a pixel" in line and "file would be about" in line and "MB" in line
    assert "--force" in line
    assert not out.exists()                            # refused before anything was rendered or written


# --------------------------------------------------------------------------- locate's memory
@pytest.fixture(scope="module")
def small_db(bolt):
    return build_database(bolt.mesh, Calibration(), DatabaseConfig(step_deg=30.0, symmetry=bolt.symmetry),
                          part_name=bolt.name)


def test_index_built_from_the_compact_store_equals_the_dense_one(small_db):
    config = RoughConfig()
    index = TemplateIndex.build(small_db, config)
    depth, mask = small_db.depth[:], small_db.mask[:]            # the whole database, dense, as before
    dense = coarse_templates(depth, mask, config.coarse_factor, 1, config.edge_span_mm(small_db.calibration))
    np.testing.assert_array_equal(index.coarse.weights, dense.weights)
    np.testing.assert_array_equal(index.coarse.values, dense.values)
    np.testing.assert_array_equal(index.coarse.outline, dense.outline)
    np.testing.assert_array_equal(index.coarse.area, dense.area)
    assert np.shares_memory(index.coarse.values, index.coarse.weights)   # no second copy of [mask; depth]


def _bolt_window(bolt, database, rotation, config):
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = (96 * 0.5, 100 * 0.5, FLOOR_MM - lowest_z(bolt.mesh, rotation))
    scene = scan_pile(bolt, pose[None], SceneConfig(parts=1, sensor=IVC3DConfig()), np.random.default_rng(3))
    calibration = scene.scan.calibration
    heights = remove_spikes(scene.scan.heights, calibration.z_scale_mm, SpikeConfig()).heights
    valid = np.isfinite(heights)
    candidate = (scene.virtual.hit_id == 0) & scene.virtual.measured & valid
    f = config.coarse_factor
    reach = search_reach(config, calibration, f)
    return SearchWindow.around(heights, valid, candidate, database.template_shape, reach), reach


@pytest.mark.parametrize("turn_deg", [(70.0, 35.0), (25.0, 140.0)])
def test_coarse_search_in_blocks_ranks_exactly_as_all_at_once(bolt, small_db, turn_deg):
    from scipy.spatial.transform import Rotation

    config = replace(LocateConfig.for_database(small_db).rough, refine_count=30)
    index = TemplateIndex.build(small_db, config)
    rotation = Rotation.from_euler("ZX", turn_deg[::-1], degrees=True).as_matrix()
    window, reach = _bolt_window(bolt, small_db, rotation, config)
    results = {size: coarse_search(index, window, reach, replace(config, block_templates=size))
               for size in (1, 7, len(small_db))}
    ranked, corners = results[len(small_db)]
    assert len(ranked) == 30
    for size in (1, 7):
        np.testing.assert_array_equal(results[size][0], ranked, err_msg=f"blocks of {size}")
        np.testing.assert_array_equal(results[size][1], corners, err_msg=f"blocks of {size}")


def test_locator_refuses_a_database_too_large_for_its_memory(small_db):
    config = LocateConfig.for_database(small_db)
    tight = replace(config, rough=replace(config.rough, memory_limit_bytes=10 * 2**20))
    with pytest.raises(DatabaseError) as info:
        Locator(small_db, tight)
    message = str(info.value)
    assert f"{len(small_db)} templates of 61 x 61 px" in message
    assert "MB of memory for the search, more than 10.5 MB (the limit set)" in message
    assert "coarser step" in message
    Locator(small_db, config)   # the machine's own limit: it fits
