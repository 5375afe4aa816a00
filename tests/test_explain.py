"""benchmarks/explain.py's reading of the ground truth: which part each pixel shows, and what a mask mostly is."""

from __future__ import annotations

import numpy as np

from benchmarks.explain import majority, seen_instances
from registration.verify import PosedModel
from scanner.calibration import Calibration
from scanner.zoo import zoo_part

from poses import lying_flat, resting_on


def test_each_pixel_shows_the_highest_part_and_a_mask_is_named_by_the_part_most_of_it_is():
    nut = zoo_part("nut")
    calibration = Calibration()
    lower = lying_flat(nut.mesh, 40.0, 50.0)
    upper = resting_on(nut.mesh, lower, lying_flat(nut.mesh, 46.0, 50.0))       # overlaps the lower one's right side
    truth = {"instances": [{"id": 3, "pose": lower.tolist()}, {"id": 5, "pose": upper.tolist()}]}
    ids = seen_instances(truth, nut.mesh, calibration)

    model = PosedModel(nut.mesh)
    on_lower, on_upper = (np.isfinite(model.heights(p, calibration)) for p in (lower, upper))
    assert (on_lower & on_upper).sum() > 50
    assert (ids[on_upper] == 5).all()                       # the upper nut hides the lower where they overlap
    assert (ids[on_lower & ~on_upper] == 3).all() and (ids[~on_lower & ~on_upper] == -1).all()
    shown = on_upper.sum() / (on_upper | on_lower).sum()     # the upper nut whole, the lower's uncovered side
    assert 0.5 < shown < 0.7 and majority(ids, on_upper | on_lower) == f"5 ({shown:.0%})"
    assert majority(ids, on_lower) == f"3 ({(on_lower & ~on_upper).sum() / on_lower.sum():.0%})"
    assert majority(ids, ~on_lower & ~on_upper) == "floor (100%)"
    assert majority(ids, np.zeros_like(on_lower)) == "-"
