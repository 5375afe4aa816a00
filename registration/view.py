"""A pick in 3-D: the scan's points, the posed model of each pick, its rough pose faintly, the grasp.

`binpick view SCAN --results results.jsonl -o pick.html` writes one self-contained HTML page
(plotly, with plotly.js embedded: it opens without a network) that a person can orbit and zoom,
with a legend whose entries switch the layers on and off. ``--glb`` writes the same scene as a
binary glTF file (trimesh) that CAD and 3-D viewers open. Colours are `scanner.style`'s.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from scanner import style
from scanner.files import refuse_inputs_as_outputs, write_bytes_atomic, write_text_atomic
from scanner.io import read_scan
from scanner.scan import Scan
from scanner.show import height_range


class ViewError(ValueError):
    """The results or the model cannot be shown; the message names the file and the problem."""


@dataclass(frozen=True)
class ViewConfig:
    """What the 3-D view shows and how.

    Attributes
    ----------
    picks : int
        Picks to show, best first.
    max_points : int
        Scan points drawn at most; a larger scan is thinned by an even stride (the page stays small
        enough to open quickly).
    point_size : float
        Marker size of the scan's points, in pixels.
    approach_length_mm : float
        Length of the approach arrow drawn before the tool point.
    axis_length_mm : float
        Length of the tool frame's axes.
    headroom_mm : float
        Room above the pile's top (and the highest pick) in the view.
    camera_eye : (3,) tuple
        Where the camera stands, in plotly's normalised scene units (the box's centre at 0).
    colour_margin_mm : float
        The colour scale ends this far above the highest posed model.
    close_up : float
        0 for the whole bin in view; else the camera looks at the best pick from this share of its
        usual distance.
    scene_width : float
        Share of the page's width the 3-D scene takes; the colour bar goes to its right.
    """

    picks: int = 1
    max_points: int = 120_000
    point_size: float = style.VIEW_POINT_SIZE
    approach_length_mm: float = 25.0
    axis_length_mm: float = 10.0
    headroom_mm: float = 15.0
    camera_eye: tuple[float, float, float] = (0.75, -1.55, 1.15)
    close_up: float = 0.0
    colour_margin_mm: float = 1.0
    scene_width: float = 0.9


CLOSE_UP = 0.35
"""``--close-up``: the camera at this share of its usual distance, looking at the best pick."""


# --------------------------------------------------------------------------- inputs
def read_record(results: str | Path, scan_path: str | Path) -> dict:
    """The result record of `scan_path` in a results file.

    Parameters
    ----------
    results : path
        JSON lines as `binpick locate` writes them, or one JSON object (as `binpick demo` writes
        ``demo.results.json``).
    scan_path : path
        The scan; matched with a record's ``scan`` as the same file, else by file name, else the
        file's only record.

    Raises
    ------
    ViewError
        The file is not JSON, or holds no record of the scan.
    """
    results = Path(results)
    if not results.is_file():
        raise FileNotFoundError(f"{results}: results file not found")
    text = results.read_text(encoding="utf-8", errors="replace")
    try:  # one JSON object (a pretty-printed demo result, or a single line)
        whole = json.loads(text)
        records = whole if isinstance(whole, list) else [whole]
    except json.JSONDecodeError:
        records = []
        for number, line in enumerate(text.splitlines(), start=1):
            if line.strip():
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ViewError(f"{results}: line {number} is not JSON ({exc.msg})") from None
    records = [r for r in records if isinstance(r, dict)]
    if not records:
        raise ViewError(f"{results}: no result records")
    same = [r for r in records if _same_file(r.get("scan"), scan_path, results.parent)]
    named = [r for r in records if r.get("scan") and Path(r["scan"]).name == Path(scan_path).name]
    for found in (same, named, records if len(records) == 1 else []):
        if found:
            return found[0]
    raise ViewError(f"{results}: no record for {scan_path} (it holds {len(records)} other scans)")


def _same_file(recorded: str | None, scan_path: str | Path, results_dir: Path) -> bool:
    if not recorded:
        return False
    for candidate in (Path(recorded), results_dir / recorded):
        try:
            if candidate.exists() and os.path.samefile(candidate, scan_path):
                return True
        except OSError:
            continue
    return False


def load_mesh(db_path: str | Path | None):
    """The part's mesh (vertices, faces): from a database's ``mesh_vertices``/``mesh_faces``, else the bundled bolt."""
    if db_path is None:
        from scanner.parts import bundled_bolt

        mesh = bundled_bolt().mesh
        return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)
    from database.store import TemplateDatabase

    database = TemplateDatabase.load(db_path)
    return np.asarray(database.mesh_vertices, float), np.asarray(database.mesh_faces, int)


def record_picks(record: dict, count: int) -> list[dict]:
    """The record's first `count` picks, each with its pose and rough pose as 4 x 4 arrays."""
    picks = []
    for n, pick in enumerate(record.get("picks") or []):
        if n >= count:
            break
        try:
            pose = np.asarray(pick["pose"], float).reshape(4, 4)
            rough = np.asarray(pick.get("rough_pose", pick["pose"]), float).reshape(4, 4)
        except (KeyError, TypeError, ValueError):
            raise ViewError(f"{record.get('scan')}: pick {n + 1} has no 4 x 4 pose") from None
        picks.append({**pick, "pose": pose, "rough_pose": rough})
    return picks


# --------------------------------------------------------------------------- geometry
def scan_points(scan: Scan, max_points: int) -> np.ndarray:
    """The scan's valid points, thinned by an even stride to at most `max_points`."""
    points = scan.to_points()
    stride = max(1, int(np.ceil(len(points) / max(max_points, 1))))
    return points[::stride]


def posed_vertices(vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Model vertices mapped to the scanner frame by a 4 x 4 pose."""
    return vertices @ pose[:3, :3].T + pose[:3, 3]


def grasp_geometry(grasp: dict | None, pick: dict, config: ViewConfig) -> dict | None:
    """Tool point, approach direction and tool axes of a record's grasp (DESIGN.md's ``grasp``), or None."""
    if not grasp:
        return None
    tool = np.asarray(grasp["tool_pose"], float).reshape(4, 4) if grasp.get("tool_pose") is not None else None
    origin = tool[:3, 3] if tool is not None else np.asarray(pick.get("xyz_mm", pick["pose"][:3, 3]), float)
    if grasp.get("approach") is not None:
        approach = np.asarray(grasp["approach"], float)
    elif tool is not None:
        approach = tool[:3, 2]
    else:
        approach = np.array([0.0, 0.0, -1.0])
    approach = approach / np.linalg.norm(approach)
    axes = None if tool is None else [tool[:3, k] * config.axis_length_mm for k in range(3)]
    return {"origin": origin, "approach": approach, "start": origin - approach * config.approach_length_mm,
            "axes": axes}


def pick_label(rank: int, pick: dict) -> str:
    confidence = float(pick.get("confidence", float("nan")))
    level = style.confidence_level(confidence) if np.isfinite(confidence) else None
    return f"pick #{rank}" + (f", confidence {confidence:.0%} ({level.word})" if level else "")


# --------------------------------------------------------------------------- plotly page
def pick_figure(scan: Scan, record: dict, vertices: np.ndarray, faces: np.ndarray,
                config: ViewConfig = ViewConfig()):
    """A plotly figure: the scan's points coloured by height, each pick's posed model, its rough pose, its grasp.

    Returns
    -------
    plotly.graph_objects.Figure
    """
    import plotly.graph_objects as go

    points = scan_points(scan, config.max_points)
    picks = record_picks(record, config.picks)
    low, high = height_range(scan.heights)
    colour_top = picks_top(picks, vertices, high, config)
    name = Path(str(record.get("scan") or scan.source)).name
    traces = [go.Scatter3d(x=points[:, 0], y=points[:, 1], z=points[:, 2], mode="markers", name="scan points",
                           marker=dict(size=config.point_size, color=points[:, 2], colorscale=style.HEIGHT_COLORMAP,
                                       cmin=low, cmax=colour_top,
                                       colorbar=dict(title=dict(text="height z [mm]", side="right"), x=0.98,
                                                     xanchor="right", len=0.6, thickness=18)),
                           hovertemplate="x %{x:.1f}<br>y %{y:.1f}<br>z %{z:.2f} mm<extra>scan</extra>")]
    for rank, pick in enumerate(picks, start=1):
        group = f"pick{rank}"
        refined = posed_vertices(vertices, pick["pose"])
        rough = posed_vertices(vertices, pick["rough_pose"])
        traces.append(_mesh(go, rough, faces, f"#{rank} rough pose (NCC)", group, style.VIEW_ROUGH_COLOR,
                            style.VIEW_ROUGH_OPACITY))
        traces.append(_mesh(go, refined, faces, f"#{rank} refined pose (ICP)", group, style.VIEW_REFINED_COLOR,
                            style.VIEW_REFINED_OPACITY))
        point = np.asarray(pick.get("xyz_mm", pick["pose"][:3, 3]), float)
        level = style.confidence_level(float(pick.get("confidence", 0.0)))
        traces.append(go.Scatter3d(x=[point[0]], y=[point[1]], z=[point[2]], mode="markers+text", name=pick_label(rank, pick),
                                   legendgroup=group, text=[f"#{rank} {float(pick.get('confidence', 0)):.0%}"],
                                   textposition="top center", textfont=dict(color=level.color, size=14),
                                   marker=dict(size=6, color=level.color, line=dict(color="black", width=2)),
                                   hovertemplate="pick point<br>%{x:.2f}, %{y:.2f}, %{z:.2f} mm<extra></extra>"))
        traces += _grasp_traces(go, grasp_geometry(pick.get("grasp"), pick, config), rank, group)
    status = record.get("status", "ok")
    subtitle = pick_label(1, picks[0]) if picks else ("nothing to pick" if status != "error"
                                                      else f"error: {record.get('error')}")
    figure = go.Figure(traces)
    figure.update_layout(
        title=dict(text=f"{name}<br><sup>{subtitle}; drag to orbit, scroll to zoom, click the legend to hide</sup>",
                   x=0.02),
        margin=dict(l=0, r=0, t=60, b=0), legend=dict(x=0.0, y=0.92, bgcolor="rgba(255,255,255,0.8)"),
        scene=scene_layout(scan, picks, low, high, config))
    return figure


def scene_layout(scan: Scan, picks: list[dict], low: float, high: float, config: ViewConfig) -> dict:
    """Axes in mm at true scale, from the floor to the top of the pile (spikes above it are cut off),
    the camera looking down at the bin from the front."""
    rows, cols = scan.heights.shape
    span = np.array([cols * scan.calibration.x_pitch_mm, rows * scan.calibration.y_pitch_mm, 0.0])
    top = max([high] + [float(p["pose"][2, 3]) for p in picks]) + config.headroom_mm
    z_range = (low - 1.0, top)
    span[2] = z_range[1] - z_range[0]
    ratio = span / span[:2].max()
    layout = dict(xaxis=dict(title="x [mm] (laser line)", range=[0, span[0]]),
                  yaxis=dict(title="y [mm] (scan direction)", range=[0, span[1]]),
                  zaxis=dict(title="z [mm]", range=list(z_range)),
                  aspectmode="manual", aspectratio=dict(x=ratio[0], y=ratio[1], z=ratio[2]))
    eye = np.array(config.camera_eye)
    if config.close_up and picks:  # look at the best pick from nearby
        lows = np.array([0.0, 0.0, z_range[0]])
        centre = ((picks[0]["pose"][:3, 3] - lows) / span - 0.5) * ratio  # plotly's box: -ratio/2..ratio/2
        layout["camera"] = dict(center=dict(zip("xyz", centre)), eye=dict(zip("xyz", centre + eye * config.close_up)))
    else:
        layout["camera"] = dict(eye=dict(zip("xyz", eye)))
    layout["domain"] = dict(x=[0.0, config.scene_width], y=[0.0, 1.0])  # the colour bar beside it, not on it
    return layout


def picks_top(picks: list[dict], vertices: np.ndarray, high: float, config: ViewConfig) -> float:
    """Top of the colour scale: the highest posed model where it is below the scan's top (a bin's rim then
    saturates and the parts keep the whole colour map), else the scan's top."""
    if not picks:
        return high
    top = max(float(posed_vertices(vertices, p["pose"])[:, 2].max()) for p in picks) + config.colour_margin_mm
    return min(top, high)


def _mesh(go, vertices: np.ndarray, faces: np.ndarray, name: str, group: str, color: str, opacity: float):
    return go.Mesh3d(x=vertices[:, 0], y=vertices[:, 1], z=vertices[:, 2], i=faces[:, 0], j=faces[:, 1],
                     k=faces[:, 2], color=color, opacity=opacity, name=name, legendgroup=group, showlegend=True,
                     flatshading=True, lighting=dict(ambient=0.45, diffuse=0.8, specular=0.2),
                     hoverinfo="name")


def _grasp_traces(go, grasp: dict | None, rank: int, group: str) -> list:
    if grasp is None:
        return []
    start, origin, approach = grasp["start"], grasp["origin"], grasp["approach"]
    traces = [go.Scatter3d(x=[start[0], origin[0]], y=[start[1], origin[1]], z=[start[2], origin[2]], mode="lines",
                           name=f"#{rank} grasp approach", legendgroup=group,
                           line=dict(color=style.VIEW_GRASP_COLOR, width=8), hoverinfo="name"),
              go.Cone(x=[origin[0] - approach[0] * 3], y=[origin[1] - approach[1] * 3], z=[origin[2] - approach[2] * 3],
                      u=[approach[0]], v=[approach[1]], w=[approach[2]], sizemode="absolute", sizeref=5, anchor="tail",
                      colorscale=[[0, style.VIEW_GRASP_COLOR], [1, style.VIEW_GRASP_COLOR]], showscale=False,
                      legendgroup=group, showlegend=False, hoverinfo="skip")]
    if grasp["axes"] is not None:
        for axis, color, label in zip(grasp["axes"], ("#e41a1c", "#4daf4a", "#377eb8"), "xyz"):
            end = origin + axis
            traces.append(go.Scatter3d(x=[origin[0], end[0]], y=[origin[1], end[1]], z=[origin[2], end[2]],
                                       mode="lines", line=dict(color=color, width=5), legendgroup=group,
                                       name=f"#{rank} tool {label}", showlegend=False, hoverinfo="name"))
    return traces


def write_pick_html(figure, path: str | Path) -> Path:
    """Write the figure as one HTML page with plotly.js embedded (no network needed to open it)."""
    html = figure.to_html(include_plotlyjs=True, full_html=True, default_width="100%", default_height="100vh",
                          config={"displaylogo": False, "responsive": True})
    html = html.replace("<head>", "<head><style>html, body { margin: 0; height: 100%; overflow: hidden; }</style>", 1)
    return write_text_atomic(path, html)


# --------------------------------------------------------------------------- glTF
def pick_scene(scan: Scan, record: dict, vertices: np.ndarray, faces: np.ndarray,
               config: ViewConfig = ViewConfig()):
    """The same scene for trimesh: coloured scan points, the posed models (the rough ones translucent).

    Returns
    -------
    trimesh.Scene
    """
    import trimesh
    from matplotlib import colormaps
    from matplotlib.colors import to_rgba

    points = scan_points(scan, config.max_points)
    low, high = (float(points[:, 2].min()), float(points[:, 2].max())) if len(points) else (0.0, 1.0)
    colours = colormaps[style.HEIGHT_COLORMAP]((points[:, 2] - low) / max(high - low, 1e-9))
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.PointCloud(points, colors=(colours * 255).astype(np.uint8)), geom_name="scan points")
    for rank, pick in enumerate(record_picks(record, config.picks), start=1):
        for pose, colour, opacity, what in ((pick["pose"], style.VIEW_REFINED_COLOR, style.VIEW_REFINED_OPACITY,
                                             "refined"),
                                            (pick["rough_pose"], style.VIEW_ROUGH_COLOR, style.VIEW_ROUGH_OPACITY,
                                             "rough")):
            mesh = trimesh.Trimesh(posed_vertices(vertices, pose), faces, process=False)
            rgba = np.array(to_rgba(colour, opacity)) * 255
            mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.tile(rgba.astype(np.uint8),
                                                                                 (len(faces), 1)))
            scene.add_geometry(mesh, geom_name=f"pick {rank} {what}")
        grasp = grasp_geometry(pick.get("grasp"), pick, config)
        if grasp is not None:
            path = trimesh.load_path(np.array([[grasp["start"], grasp["origin"]]]))
            scene.add_geometry(path, geom_name=f"pick {rank} approach")
    return scene


def write_pick_glb(scene, path: str | Path) -> Path:
    """Write a trimesh scene as binary glTF."""
    return write_bytes_atomic(path, scene.export(file_type="glb"))


# --------------------------------------------------------------------------- command
@click.command()
@click.argument("scan_path", metavar="SCAN", type=click.Path(dir_okay=False))
@click.option("--results", "results_path", required=True, type=click.Path(dir_okay=False),
              help="Results of locate (JSON lines) or demo (demo.results.json) holding SCAN's record.")
@click.option("-o", "--out", type=click.Path(dir_okay=False),
              help="HTML page to write (default: SCAN.pick.html).")
@click.option("--glb", "glb_path", type=click.Path(dir_okay=False), help="Also write the scene as binary glTF.")
@click.option("--picks", default=1, show_default=True, type=click.IntRange(min=1), help="Picks to show, best first.")
@click.option("--db", "db_path", type=click.Path(dir_okay=False),
              help="Database whose mesh to pose (default: the bundled bolt).")
@click.option("--calibration", "calibration_path", type=click.Path(dir_okay=False),
              help="Calibration JSON (default: the one beside SCAN).")
@click.option("--close-up", is_flag=True, help="Start with the camera near the best pick, not on the whole bin.")
def view(scan_path, results_path, out, glb_path, picks, db_path, calibration_path, close_up):
    """Write a 3-D page of a scan's picks: points by height, posed models, rough poses, grasps."""
    out = Path(out) if out else Path(scan_path).with_suffix(".pick.html")
    refuse_inputs_as_outputs([out, glb_path], [scan_path, results_path, db_path, calibration_path])
    scan = read_scan(scan_path, calibration_path)
    record = read_record(results_path, scan_path)
    vertices, faces = load_mesh(db_path)
    config = ViewConfig(picks=picks, close_up=CLOSE_UP if close_up else 0.0)
    write_pick_html(pick_figure(scan, record, vertices, faces, config), out)
    click.echo(f"wrote {out}")
    if glb_path:
        write_pick_glb(pick_scene(scan, record, vertices, faces, config), glb_path)
        click.echo(f"wrote {glb_path}")
