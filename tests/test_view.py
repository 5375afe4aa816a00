"""`binpick view`: a pick in 3-D as a self-contained HTML page (rendered in a real headless Chromium) and as GLB."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from benchmarks.browser import BrowserConfig, HeadlessChromium, find_chromium
from registration.cli import main
from registration.verify import PosedModel
from registration.view import ViewConfig, ViewError, pick_figure, posed_vertices, read_record, scene_layout
from scanner.calibration import Calibration
from scanner.io import read_scan, write_scan
from scanner.scan import Scan

FLOOR_MM = 10.0
LYING = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # the bolt's axis along y


def pose(rotation: np.ndarray, xyz) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, xyz
    return matrix


@pytest.fixture(scope="module")
def scene(tmp_path_factory, bolt):
    """A 40 x 40 mm scan of one bolt lying on the floor, a missing strip beside it, and a result record
    whose pick is the true pose, its rough pose 4 deg and 0.4 mm off, with a grasp tilted 20 deg."""
    folder = tmp_path_factory.mktemp("view")
    calibration = Calibration(number_of_profiles=80, width_px=80)
    true_pose = pose(LYING, [20.0, 20.0, FLOOR_MM + 4.0])
    model = PosedModel(bolt.mesh).heights(true_pose, calibration)
    heights = np.where(np.isfinite(model), np.fmax(model, FLOOR_MM), FLOOR_MM)
    heights[:, 60:64] = np.nan  # a shadow: missing data
    scan_path = write_scan(Scan(heights, calibration, "one_bolt.png"), folder / "one_bolt.png")
    rough = pose(Rotation.from_euler("z", 4, degrees=True).as_matrix() @ LYING, [20.4, 20.0, FLOOR_MM + 4.0])
    approach = Rotation.from_euler("x", 20, degrees=True).apply([0.0, 0.0, -1.0])
    tool = pose(Rotation.from_euler("x", 180 + 20, degrees=True).as_matrix(), true_pose[:3, 3] + [0, 0, 4.0])
    pick = {"pose": true_pose.tolist(), "rough_pose": rough.tolist(), "confidence": 0.93, "ncc": 0.9,
            "xyz_mm": true_pose[:3, 3].tolist(),
            "grasp": {"tool_pose": tool.tolist(), "approach": approach.tolist(), "clearance_mm": 3.0, "pick_point": 0}}
    other = {"scan": "elsewhere/other.png", "status": "no_candidate", "error": None, "picks": []}
    record = {"scan": str(scan_path), "status": "ok", "error": None, "picks": [pick]}
    results = folder / "results.jsonl"
    results.write_text(json.dumps(other) + "\n" + json.dumps(record) + "\n")
    return {"folder": folder, "scan": scan_path, "results": results, "record": record, "pose": true_pose,
            "rough": rough, "calibration": calibration}


@pytest.fixture(scope="module")
def page(scene):
    """The page `binpick view` writes for the scene (and its GLB)."""
    out, glb = scene["folder"] / "pick.html", scene["folder"] / "pick.glb"
    result = CliRunner().invoke(main, ["view", str(scene["scan"]), "--results", str(scene["results"]),
                                       "-o", str(out), "--glb", str(glb)])
    assert result.exit_code == 0, result.output
    return out, glb


def test_record_is_found_by_file_and_by_name(scene, tmp_path):
    assert read_record(scene["results"], scene["scan"])["picks"][0]["confidence"] == 0.93
    moved = tmp_path / "one_bolt.png"  # the same name in another folder: matched by name
    moved.write_bytes(scene["scan"].read_bytes())
    assert read_record(scene["results"], moved)["scan"] == str(scene["scan"])
    with pytest.raises(ViewError, match=r"results.jsonl: no record for .*nobody.png \(it holds 2 other scans\)"):
        read_record(scene["results"], tmp_path / "nobody.png")


def test_a_demo_result_file_is_read_too(scene, tmp_path):
    single = tmp_path / "demo.results.json"
    single.write_text(json.dumps(scene["record"], indent=1))
    assert read_record(single, tmp_path / "anything.png")["status"] == "ok"


def test_figure_poses_the_model_and_draws_the_grasp(scene, bolt):
    scan = read_scan(scene["scan"])
    vertices, faces = np.asarray(bolt.mesh.vertices), np.asarray(bolt.mesh.faces)
    figure = pick_figure(scan, scene["record"], vertices, faces)
    traces = {t.name: t for t in figure.data}
    assert {"scan points", "#1 refined pose (ICP)", "#1 rough pose (NCC)", "#1 grasp approach"} <= set(traces)
    points = traces["scan points"]
    assert len(points.x) == np.isfinite(scan.heights).sum()  # every valid point, none of the missing strip
    refined = traces["#1 refined pose (ICP)"]
    expected = posed_vertices(vertices, scene["pose"])
    np.testing.assert_allclose(np.c_[refined.x, refined.y, refined.z], expected, atol=1e-9)
    assert traces["#1 rough pose (NCC)"].opacity < refined.opacity  # the rough pose faintly
    # the model's top (the lying bolt's head, radius 6.5 mm over its axis) is where the scan's top is
    assert np.max(refined.z) == pytest.approx(np.nanmax(scan.heights), abs=0.1)
    approach = traces["#1 grasp approach"]
    end = np.array([approach.x[-1], approach.y[-1], approach.z[-1]])
    np.testing.assert_allclose(end, np.asarray(scene["record"]["picks"][0]["grasp"]["tool_pose"])[:3, 3])
    assert "confidence 93% (sure)" in figure.layout.title.text


def test_scene_keeps_true_scale(scene):
    scan = read_scan(scene["scan"])
    layout = scene_layout(scan, [{"pose": scene["pose"]}], FLOOR_MM, 16.5, ViewConfig())
    ratio = layout["aspectratio"]
    assert ratio["x"] == pytest.approx(1.0) and ratio["y"] == pytest.approx(1.0)
    z_span = layout["zaxis"]["range"][1] - layout["zaxis"]["range"][0]
    assert ratio["z"] == pytest.approx(z_span / 40.0)


def test_page_is_self_contained(page):
    html = page[0].read_text()
    assert "<script src=" not in html  # nothing fetched: plotly.js is in the page
    assert "Plotly.newPlot" in html and len(html) > 1_000_000


def test_glb_round_trips(page, scene, bolt):
    import trimesh

    loaded = trimesh.load(page[1], file_type="glb")
    names = set(loaded.geometry)
    assert {"scan points", "pick 1 refined", "pick 1 rough"} <= names
    refined = loaded.dump(concatenate=False)
    posed = [g for g in refined if len(g.vertices) == len(bolt.mesh.vertices) and
             np.allclose(g.vertices, posed_vertices(np.asarray(bolt.mesh.vertices), scene["pose"]), atol=1e-3)]
    assert posed, "the refined pose's mesh is not in the GLB at its pose"


def test_bad_results_end_in_one_line(scene, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"scan": "a.png"}\nnot json\n')
    result = CliRunner().invoke(main, ["view", str(scene["scan"]), "--results", str(bad), "-o", str(tmp_path / "p.html")])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [f"binpick: error: {bad}: line 2 is not JSON (Expecting value)"]
    result = CliRunner().invoke(main, ["view", str(scene["scan"]), "--results", str(scene["results"]),
                                       "-o", str(scene["results"])])
    assert result.exit_code == 2 and "the output is also an input" in result.output
    assert not (tmp_path / "p.html").exists()


# --------------------------------------------------------------------------- in a real browser
@pytest.fixture(scope="module")
def rendered(page):
    """The page opened in headless Chromium: its screenshot, its errors and the URLs it asked for."""
    if find_chromium() is None:
        pytest.fail("chromium is not installed: run `make system`")
    with HeadlessChromium(BrowserConfig(width_px=900, height_px=700)) as browser:
        tab = browser.open(page[0].resolve().as_uri(), ready="document.querySelector('.js-plotly-plot canvas') !== null")
        try:
            png = tab.screenshot()
            (page[0].parent / "pick.screenshot.png").write_bytes(png)  # to look at when the test fails
            return {"png": png, "errors": tab.errors(), "requests": tab.requests(),
                    "webgl": tab.evaluate("Boolean(document.createElement('canvas').getContext('webgl'))")}
        finally:
            tab.close()


def test_canvas_is_drawn(rendered):
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(rendered["png"])).convert("RGB"))
    assert image.shape[:2] == (700, 900)
    assert rendered["webgl"]
    plot = image[150:650, 100:750]  # the 3-D scene, below the title and right of the legend
    colours = np.unique(plot.reshape(-1, 3), axis=0)
    print(f"{len(colours)} colours in the plot area")
    assert len(colours) > 200, f"only {len(colours)} colours: the canvas is blank"
    # the viridis floor (dark purple) and the light model are both on screen
    dark_purple = (plot[..., 0] > 50) & (plot[..., 0] < 90) & (plot[..., 1] < 40) & (plot[..., 2] > 70)
    assert dark_purple.sum() > 1000


def test_page_logs_no_errors_and_needs_no_network(rendered):
    assert rendered["errors"] == []
    assert all(url.startswith(("file:", "data:", "blob:")) for url in rendered["requests"]), rendered["requests"]


def test_the_model_comes_from_the_database(scene, tmp_path):
    import trimesh

    from database.store import TemplateDatabase

    stl, db = tmp_path / "box.stl", tmp_path / "box.npz"
    trimesh.creation.box((10.0, 20.0, 30.0)).export(stl, file_type="stl")
    built = CliRunner().invoke(main, ["build-db", str(stl), "-o", str(db), "--step", "45"])
    assert built.exit_code == 0, built.output
    out = tmp_path / "box.html"
    result = CliRunner().invoke(main, ["view", str(scene["scan"]), "--results", str(scene["results"]),
                                       "--db", str(db), "-o", str(out)])
    assert result.exit_code == 0, result.output
    html = out.read_text()
    database = TemplateDatabase.load(db)
    figure = pick_figure(read_scan(scene["scan"]), scene["record"], database.mesh_vertices, database.mesh_faces)
    refined = next(t for t in figure.data if t.name == "#1 refined pose (ICP)")
    assert len(refined.x) == len(database.mesh_vertices) == 8  # the box's corners, not the bolt's
    assert '"name":"#1 refined pose (ICP)"' in html


def test_a_scan_with_nothing_to_pick_shows_the_scan_alone(scene, bolt):
    record = {"scan": str(scene["scan"]), "status": "no_candidate", "error": None, "picks": []}
    figure = pick_figure(read_scan(scene["scan"]), record, np.asarray(bolt.mesh.vertices), np.asarray(bolt.mesh.faces))
    assert [t.name for t in figure.data] == ["scan points"]
    assert "nothing to pick" in figure.layout.title.text
