"""registration.evaluate: hand-made results records against simulated ground truth, every summary number checked."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from registration.evaluate import EvaluationReport, evaluate, format_table, write_summary
from registration.metrics import DEFAULT_THRESHOLDS, add_s
from scanner.parts import bundled_bolt
from scanner.pile import Bin
from scanner.scene import GROUND_TRUTH_SUFFIX, SceneConfig, simulate_piles

SMALL = SceneConfig(parts=5, bin=Bin((50.0, 50.0), (60.0, 60.0)))
SEED = 0
LOOSE, STRICT = (t.name for t in DEFAULT_THRESHOLDS)
OFF_MM, ROUGH_OFF_MM = 5.0, 10.0
SCANS = "scans"   # the folder the records name: ground truth is looked up by file name only


def along_axis(pose, distance_mm: float) -> np.ndarray:
    """`pose` slid by `distance_mm` along the bolt's axis.

    With the mesh vertices as model points, ADD-S sees about 4 of a 5-mm slide along the
    axis (the shank's vertices sit on three rings), but only 2.4 mm of a 5-mm sideways
    shift: under the loose limit of 10 % of the 27.3-mm diameter.
    """
    moved = np.array(pose, dtype=float)
    moved[:3, 3] += distance_mm * moved[:3, 2]
    return moved


def ok_record(name, pose, rough_pose, confidence, timing):
    pick = {"pose": np.asarray(pose).tolist(), "rough_pose": np.asarray(rough_pose).tolist(),
            "confidence": confidence, "ncc": 0.9, "fitness": 0.9, "rmse_mm": 0.1, "template": 0}
    return {"scan": f"{SCANS}/{name}.png", "status": "ok", "error": None, "picks": [pick], "timing_ms": timing}


def write_truth(folder, name, truth):
    (folder / f"{name}{GROUND_TRUTH_SUFFIX}").write_text(json.dumps(truth))


def instance_pose(truth, instance_id):
    return np.array(next(r["pose"] for r in truth["instances"] if r["id"] == instance_id))


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Three simulated scenes plus ground-truth copies, and seven records, one of each kind of outcome."""
    folder = tmp_path_factory.mktemp("gt")
    bolt = bundled_bolt()
    scenes = list(simulate_piles(3, seed=SEED, config=SMALL, part=bolt))
    for scene in scenes:
        scene.write(folder)
    # a scene whose topmost bolt has something on it (pickable by the definition, but not free)
    covered = next(s for s in scenes if s.truth["topmost"] not in s.truth["pick_order"])
    free_top, off = [s for s in scenes if s is not covered][:2]
    assert free_top.truth["pick_order"] and off.truth["pick_order"]
    buried_scene = next(s for s in scenes if any(not r["pickable"] and r["id"] != s.truth["topmost"]
                                                 for r in s.truth["instances"]))
    buried_id = next(r["id"] for r in buried_scene.truth["instances"]
                     if not r["pickable"] and r["id"] != buried_scene.truth["topmost"])
    empty = copy.deepcopy(free_top.truth)
    empty.update(instances=[], topmost=None, pick_order=[])
    # nothing free, but a topmost bolt: still pickable by the definition, so no_candidate is a miss
    all_covered = copy.deepcopy(covered.truth)
    all_covered["pick_order"] = []
    for record in all_covered["instances"]:
        record["pickable"] = False
    for name, truth in [("buried", buried_scene.truth), ("miss", all_covered), ("empty", empty),
                        ("broken", free_top.truth)]:
        write_truth(folder, name, truth)

    top_id, off_id = free_top.truth["pick_order"][0], off.truth["pick_order"][0]
    perfect = instance_pose(free_top.truth, top_id)
    shifted = along_axis(instance_pose(off.truth, off_id), OFF_MM)
    topmost = instance_pose(covered.truth, covered.truth["topmost"])
    buried = instance_pose(buried_scene.truth, buried_id)
    records = [
        ok_record(free_top.name, perfect, perfect, 0.95, {"segment": 1.0, "ncc": 8.0, "icp": 3.0, "total": 12.0}),
        ok_record(off.name, shifted, shifted, 0.9, {"segment": 1.0, "ncc": 6.0, "icp": 3.0, "total": 20.0}),
        ok_record(covered.name, topmost, along_axis(topmost, ROUGH_OFF_MM), 0.95,
                  {"segment": 1.0, "ncc": 10.0, "icp": 3.0, "total": 30.0}),
        ok_record("buried", buried, buried, 0.5, {"segment": 1.0, "ncc": 4.0, "icp": 3.0, "total": 40.0}),
        {"scan": f"{SCANS}/miss.png", "status": "no_candidate", "error": None, "picks": [],
         "timing_ms": {"segment": 1.0, "total": 2.0}},
        {"scan": f"{SCANS}/empty.png", "status": "no_candidate", "error": None, "picks": [],
         "timing_ms": {"segment": 1.0, "total": 3.0}},
        {"scan": f"{SCANS}/broken.png", "status": "error", "error": "scans/broken.png: cannot read", "picks": [],
         "timing_ms": {}},
    ]
    vertices = bolt.mesh.vertices
    add_s_off = add_s(shifted, instance_pose(off.truth, off_id), vertices)
    add_s_rough = add_s(along_axis(topmost, ROUGH_OFF_MM), topmost, vertices)
    return {"folder": folder, "records": records, "bolt": bolt, "add_s_off": add_s_off,
            "add_s_rough": add_s_rough, "names": [free_top.name, off.name, covered.name],
            "top_is_topmost": free_top.truth["topmost"] == top_id,
            "ids": {"top": top_id, "off": off_id, "covered": covered.truth["topmost"], "buried": buried_id}}


@pytest.fixture(scope="module")
def report(bench) -> EvaluationReport:
    return evaluate(bench["records"], bench["folder"])


def test_the_bench_is_what_the_numbers_below_assume(bench):
    # the 5-mm pick fails the loose threshold, and the 10-mm rough pose is further off still
    assert bench["add_s_off"] >= 0.10 * bench["bolt"].diameter_mm
    assert bench["add_s_rough"] > bench["add_s_off"]


def test_counts_and_rates(report):
    summary = report.summary()
    assert (summary["scans"], summary["ok"], summary["no_candidate"], summary["error"]) == (7, 4, 2, 1)
    # right: the perfect pick, the covered topmost, the empty scene's no_candidate
    assert summary["success_rate"] == {LOOSE: 3 / 7, STRICT: 3 / 7}
    # free: the covered topmost no longer counts
    assert summary["free_success_rate"] == {LOOSE: 2 / 7, STRICT: 2 / 7}
    # the 5-mm pick at confidence 0.9; the buried one at 0.5 is wrong but not confident
    assert summary["false_pick_rate"] == 1 / 7
    assert summary["matched"] == 4


def test_error_statistics_over_the_matched_picks(report, bench):
    summary = report.summary()
    refined, rough = summary["refined"], summary["rough"]
    # refined translations 0, 5, 0, 0; rough 0, 5, 10, 0 (np.percentile, linear)
    assert refined["translation_mm"] == pytest.approx({"median": 0.0, "p95": 0.85 * OFF_MM}, abs=1e-4)
    assert rough["translation_mm"] == pytest.approx({"median": OFF_MM / 2, "p95": OFF_MM + 0.85 * OFF_MM}, abs=1e-4)
    assert refined["axis_deg"] == pytest.approx({"median": 0.0, "p95": 0.0}, abs=1e-4)
    assert rough["axis_deg"] == pytest.approx({"median": 0.0, "p95": 0.0}, abs=1e-4)
    s5, s10 = bench["add_s_off"], bench["add_s_rough"]
    assert refined["add_s_mm"] == pytest.approx({"median": 0.0, "p95": 0.85 * s5}, abs=1e-3)
    assert rough["add_s_mm"] == pytest.approx({"median": s5 / 2, "p95": s5 + 0.85 * (s10 - s5)}, abs=1e-3)
    # only the covered topmost's refinement improved on its rough pose; ties do not count
    assert summary["refined_better_fraction"] == 1 / 4


def test_timing(report):
    time = report.summary()["time_ms"]
    # totals 12, 20, 30, 40, 2, 3 (the error record has none)
    assert time["median"] == pytest.approx(16.0)
    assert time["p95"] == pytest.approx(37.5)
    assert time["stages"] == {"segment": 1.0, "ncc": 7.0, "icp": 3.0}


def test_rows(report, bench):
    rows = {row.scan.split("/")[-1].removesuffix(".png"): row for row in report.rows}
    top, off, covered = (rows[name] for name in bench["names"])
    ids = bench["ids"]
    assert [row.status for row in report.rows] == ["ok"] * 4 + ["no_candidate"] * 2 + ["error"]
    assert (top.instance, top.free, top.topmost) == (ids["top"], True, bench["top_is_topmost"])
    assert top.correct == {LOOSE: True, STRICT: True} and top.correct_free == {LOOSE: True, STRICT: True}
    assert top.errors["translation_mm"] == 0.0 and top.errors["add_s_mm"] == 0.0
    assert top.errors["axis_deg"] == pytest.approx(0.0, abs=1e-4) and top.confidence == 0.95
    assert (off.instance, off.false_pick, off.correct[LOOSE]) == (ids["off"], True, False)
    assert off.errors["translation_mm"] == pytest.approx(OFF_MM, abs=1e-4)
    assert (covered.instance, covered.free, covered.topmost) == (ids["covered"], False, True)
    assert covered.correct == {LOOSE: True, STRICT: True} and covered.correct_free == {LOOSE: False, STRICT: False}
    assert covered.rough_errors["translation_mm"] == pytest.approx(ROUGH_OFF_MM, abs=1e-4)
    buried = rows["buried"]
    assert (buried.instance, buried.free, buried.topmost, buried.false_pick) == (ids["buried"], False, False, False)
    assert buried.correct == {LOOSE: False, STRICT: False}
    assert rows["miss"].correct == {LOOSE: False, STRICT: False} and rows["miss"].instance is None
    assert rows["empty"].correct == {LOOSE: True, STRICT: True}
    assert rows["broken"].message == "scans/broken.png: cannot read" and not rows["broken"].false_pick
    assert rows["broken"].correct == {LOOSE: False, STRICT: False}


@pytest.mark.parametrize("confident, rate", [(0.95, 0.0), (0.9, 1 / 7), (0.5, 2 / 7), (0.96, 0.0)])
def test_false_picks_start_at_the_confidence_given(bench, confident, rate):
    report = evaluate(bench["records"], bench["folder"], confident=confident)
    # the right picks at 0.95 never count; the 5-mm one from 0.9, the buried one from 0.5
    assert report.summary()["false_pick_rate"] == rate


def test_results_file_and_records_give_the_same_report(bench, report, tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in bench["records"]))
    assert evaluate(path, bench["folder"]).summary() == report.summary()
    assert evaluate(str(path), bench["folder"]).summary() == report.summary()


def test_model_points_can_be_given(bench):
    # one point at the origin: ADD-S is the origin's displacement, exactly 5 mm for the shifted pick
    report = evaluate(bench["records"][:2], bench["folder"], model_points=np.zeros((1, 3)))
    assert report.rows[0].errors["add_s_mm"] == 0.0
    assert report.rows[1].errors["add_s_mm"] == pytest.approx(OFF_MM, abs=1e-4)


def test_a_pick_in_an_empty_scene_is_a_false_pick_with_no_errors(bench):
    record = ok_record("empty", np.eye(4), np.eye(4), 0.9, {"total": 5.0})
    summary = evaluate([record], bench["folder"]).summary()
    assert summary["success_rate"] == {LOOSE: 0.0, STRICT: 0.0}
    assert summary["false_pick_rate"] == 1.0 and summary["matched"] == 0
    assert summary["refined"]["translation_mm"] == {"median": None, "p95": None}
    assert summary["refined_better_fraction"] is None
    assert summary["time_ms"] == {"median": 5.0, "p95": 5.0, "stages": {}}


def test_missing_ground_truth_names_the_scan(bench):
    records = bench["records"][:1] + [{"scan": "scans/nowhere0007.png", "status": "no_candidate", "picks": []}]
    with pytest.raises(ValueError, match="nowhere0007"):
        evaluate(records, bench["folder"])


def test_malformed_records_are_refused_with_the_scan_named(bench):
    with pytest.raises(ValueError, match="miss.png.*no picks"):
        evaluate([{"scan": "scans/miss.png", "status": "ok", "picks": []}], bench["folder"])
    with pytest.raises(ValueError, match="miss.png.*status"):
        evaluate([{"scan": "scans/miss.png", "status": "done", "picks": []}], bench["folder"])
    skewed = ok_record("miss", 2 * np.eye(4), np.eye(4), 0.9, {})
    with pytest.raises(ValueError, match="miss.png.*not a rotation"):
        evaluate([skewed], bench["folder"])


def test_no_records_give_an_empty_summary(bench):
    summary = evaluate([], bench["folder"]).summary()
    assert summary["scans"] == 0 and summary["success_rate"] == {LOOSE: None, STRICT: None}
    assert summary["false_pick_rate"] is None


def test_format_table(report, bench):
    table = format_table(report)
    header = ("| scan | status | instance | translation mm | axis deg | rough translation mm | rough axis deg "
              "| confidence | correct (strict 0.5mm/2deg) | time ms |")
    assert table.splitlines()[0] == header
    for name in bench["names"] + ["buried", "miss", "empty", "broken"]:
        assert f"| {name}.png |" in table
    off_line = next(line for line in table.splitlines() if line.startswith(f"| {bench['names'][1]}.png |"))
    assert "| 5.00 |" in off_line and "| 0.90 |" in off_line and "| no |" in off_line and "| 20.0 |" in off_line
    assert "| metric | value |" in table
    assert "| success (strict 0.5mm/2deg) | 42.9 % |" in table
    assert "| false picks | 14.3 % |" in table
    assert "| time per scan ms (median / p95) | 16.0 / 37.5 |" in table


def test_write_summary_round_trips_through_json(report, tmp_path):
    path = write_summary(report, tmp_path / "out" / "summary.json")
    loaded = json.loads(path.read_text())
    assert loaded["summary"] == report.summary()
    assert loaded["rows"] == [row.to_dict() for row in report.rows]
    assert loaded["confident"] == 0.8 and [t["name"] for t in loaded["thresholds"]] == [LOOSE, STRICT]
