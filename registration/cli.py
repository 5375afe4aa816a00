"""The `binpick` command: a thin layer over the public API of the three stages.

Every subcommand has ``--help``; bad input ends the command with a one-line message
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from scanner.calibration import Calibration, CalibrationError
from scanner.files import OutputError, refuse_inputs_as_outputs
from scanner.scan import ScanError
from scanner.zoo import zoo_names

from .options import (ANGLE_DEG, AXIS, FRACTION, NON_NEGATIVE, POSITIVE, ROI_MM, SEED, STEP_DEG, THREADS, WORKERS,
                      InputFile)

EXIT_BAD_INPUT = 2
EXIT_FAILURES = 1


class UserError(Exception):
    """Bad input that the command reports in one line."""


# Errors that mean bad input, not a bug: shown as one line, exit status 2.
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, ScanError, CalibrationError, FileNotFoundError,
                                                 IsADirectoryError, PermissionError, ValueError, OutputError)


class BinpickGroup(click.Group):
    """A click group that turns bad input, its own usage errors included, into one-line messages."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except USER_ERRORS as exc:
            click.echo(f"binpick: error: {_one_line(exc)}", err=True)
            ctx.exit(EXIT_BAD_INPUT)
        except OSError as exc:  # a full disk, an I/O error: the path and the cause, not a traceback
            where = f"{exc.filename}: " if exc.filename else ""
            click.echo(f"binpick: error: {where}{_one_line(exc) if not exc.strerror else exc.strerror}", err=True)
            ctx.exit(EXIT_BAD_INPUT)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.UsageError as exc:  # a bad option or argument: one line, and where to look
            command = f" {exc.ctx.info_name}" if exc.ctx and exc.ctx.parent else ""
            click.echo(f"binpick: error: {_one_line(exc.format_message())} (see binpick{command} --help)", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click.exceptions.ClickException as exc:
            click.echo(f"binpick: error: {_one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code)
        except click.exceptions.Abort:
            click.echo("binpick: aborted", err=True)
            sys.exit(EXIT_FAILURES)
        sys.exit(result if isinstance(result, int) else 0)


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def load_calibration(path: str | None) -> Calibration | None:
    return Calibration.load(path) if path else None


@click.group(cls=BinpickGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", is_flag=True, help="Log what the stages do.")
def main(verbose: bool) -> None:
    """binpick: find the pose of the best part to pick in a laser range image of a bin."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


# --------------------------------------------------------------------------- scanner
@main.command()
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for NAME.png, NAME.json (calibration) and NAME.gt.json (ground truth); "
                   "with --format icon, NAME.xml + NAME.dat for the first two.")
@click.option("--count", default=1, show_default=True, type=click.IntRange(min=1),
              help="Independent piles to simulate (thesis Test 2); ignored with --sequence.")
@click.option("--parts", default=15, show_default=True, type=click.IntRange(min=0), help="Parts per pile.")
@click.option("--standing", default=0, show_default=True, type=click.IntRange(min=0),
              help="Of those, parts first stood upright on the floor.")
@click.option("--seed", default=0, show_default=True, type=SEED, help="Seed of the first pile.")
@click.option("--sequence", is_flag=True,
              help="Thesis Test 1: one pile, emptied part by part (remove the topmost, settle, rescan).")
@click.option("--bin-walls", is_flag=True, help="Show the bin's walls in the scan (a rim higher than the parts).")
@click.option("--angle", "angle_deg", default=30.0, show_default=True, type=ANGLE_DEG,
              help="Triangulation angle of the camera in degrees.")
@click.option("--camera-side", type=click.Choice(["+y", "-y"]), default="+y", show_default=True,
              help="Side of the laser sheet the camera sits on.")
@click.option("--noise", "noise_mm", default=0.05, show_default=True, type=NON_NEGATIVE,
              help="Range noise sigma in mm.")
@click.option("--calibration", "calibration_path", type=InputFile("calibration file"),
              help="Calibration JSON of the virtual scanner (default: the thesis's).")
@click.option("--model", type=InputFile("model file"),
              help="STL (or OBJ/PLY) of the part, in mm (default: the bundled M8x16 bolt).")
@click.option("--part", "part_name", type=click.Choice(zoo_names(), case_sensitive=False),
              help="A test part generated by code (scanner.zoo), instead of --model.")
@click.option("--format", "scan_format", type=click.Choice(["png", "icon"]), default="png", show_default=True,
              help="png: NAME.png + NAME.json; icon: SICK's iCon frame NAME.xml + NAME.dat.")
@click.option("--force", is_flag=True,
              help="Write into a folder that holds scans already (those of the same names are replaced).")
def simulate(out_dir, count, parts, standing, seed, sequence, bin_walls, angle_deg, camera_side, noise_mm,
             calibration_path, model, part_name, scan_format, force):
    """Simulate settled piles, scan them with the virtual IVC-3D and write scans with ground truth.

    A folder that holds scans already is refused without --force: the new scans would
    replace some of the old ones (names count from 0 whatever the seed) and leave others.
    """
    from dataclasses import replace

    from tqdm import tqdm

    from scanner.ivc3d import IVC3DConfig
    from scanner.scene import SceneConfig, simulate_piles, simulate_sequence

    if standing > parts:
        raise UserError(f"--standing {standing} is more than --parts {parts}")
    _refuse_earlier_scans(Path(out_dir), force)
    planned = [Path(out_dir) / f"{prefix}{i:04d}{suffix}" for prefix in ("pile", "seq")
               for i in range(max(count, parts)) for suffix in (".png", ".json", ".gt.json", ".xml", ".dat")]
    refuse_inputs_as_outputs(planned, [calibration_path, model])
    part = _load_part(model, part_name)
    calibration = load_calibration(calibration_path) or Calibration()
    sensor = IVC3DConfig(triangulation_angle_deg=angle_deg, camera_side=1 if camera_side == "+y" else -1,
                         noise_sigma_mm=noise_mm)
    config = SceneConfig(parts=parts, standing=standing, bin_walls=bin_walls, calibration=calibration,
                         sensor=sensor)
    if part_name:
        from scanner.zoo import zoo_entry

        config = replace(config, pile=zoo_entry(part_name).pile)
    if sequence:
        scenes, total = simulate_sequence(seed, config, part), parts
    else:
        scenes, total = simulate_piles(count, seed, config, part), count
    for scene in tqdm(scenes, total=total, desc="simulate", unit="scan"):
        scene.write(out_dir, format=scan_format)
    click.echo(f"wrote {total} scan(s) to {out_dir}")


@main.command()
@click.argument("scan_path", metavar="SCAN", type=click.Path(dir_okay=False))
@click.option("-o", "--out", type=click.Path(dir_okay=False), help="PNG to write (default: SCAN.view.png).")
@click.option("--calibration", "calibration_path", type=InputFile("calibration file"),
              help="Calibration JSON (default: the one beside SCAN).")
@click.option("--gt", "gt_path", type=InputFile("ground-truth file"),
              help="Ground truth JSON to outline (default: SCAN.gt.json where it exists).")
@click.option("--no-gt", is_flag=True, help="Do not outline the ground truth even where it exists.")
@click.option("--model", type=InputFile("model file"),
              help="Mesh of the part, for the outlines of a part other than a generated bolt.")
def show(scan_path, out, calibration_path, gt_path, no_gt, model):
    """Write a false-colour picture of a scan, with missing data and ground-truth outlines."""
    from scanner.io import calibration_path as beside
    from scanner.io import read_scan
    from scanner.scene import GROUND_TRUTH_SUFFIX, load_ground_truth
    from scanner.show import save_height_picture

    out = Path(out) if out else Path(scan_path).with_suffix(".view.png")
    gt = Path(gt_path) if gt_path else Path(scan_path).with_suffix("").with_suffix(GROUND_TRUTH_SUFFIX)
    refuse_inputs_as_outputs([out], [scan_path, calibration_path, beside(scan_path), gt, model])
    scan = read_scan(scan_path, calibration_path)
    outlines = []
    if not no_gt and (gt_path or gt.exists()):
        truth = load_ground_truth(gt)
        outlines = _truth_outlines(truth, scan.calibration, model)
    save_height_picture(scan.heights, scan.calibration, out, outlines, title=Path(scan_path).name)
    click.echo(f"wrote {out}")


# --------------------------------------------------------------------------- database
class StepType(click.ParamType):
    """``--step``: "auto" or a finite number of degrees in (0, 90] (`registration.options.STEP_DEG`)."""

    name = "auto|degrees"

    def convert(self, value, param, ctx):
        if isinstance(value, str) and value.strip().lower() == "auto":
            return "auto"
        return STEP_DEG.convert(value, param, ctx)


@main.command("build-db")
@click.argument("model", required=False, type=InputFile("model file"))
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Database file to write (.npz).")
@click.option("--calibration", "calibration_path", type=InputFile("calibration file"),
              help="The scanner's calibration JSON: sets the templates' pixel pitch (default: the thesis's).")
@click.option("--step", "step_deg", default="auto", show_default=True, type=StepType(),
              help="Angular step in degrees (10: about the thesis's 690 templates for the bolt, 5: its 2600), "
                   "or auto: from the part's size, the pixel pitch and the memory budget (said before the build).")
@click.option("--force", is_flag=True,
              help="Build even a database over the budget (file, memory) or at a step finer than a pixel.")
@click.option("--sampling", type=click.Choice(["auto", "grid", "so3"]), default="auto", show_default=True,
              help="The thesis's x/z grid (axially symmetric parts), near-uniform SO(3), or auto.")
@click.option("--symmetry", default="auto", show_default=True,
              help="auto (detect from the mesh; a part round to within a pixel is taken as round), none, "
                   "axial (continuous), or n for n-fold; +flip if it also looks the same upside down "
                   "(a half turn about the model's x axis): axial+flip, 6+flip.")
@click.option("--axis", default="0,0,1", show_default=True, type=AXIS,
              help="Symmetry axis in the model frame, for --symmetry.")
@click.option("--scale", default=1.0, show_default=True, type=POSITIVE,
              help="Factor from the model's units to mm (1000 for metres).")
@click.option("--occlusion/--no-occlusion", default=False, show_default=True,
              help="Render what the scanner's camera sees, with its self-occlusion under the triangulation angle.")
@click.option("--angle", "angle_deg", default=30.0, show_default=True, type=ANGLE_DEG,
              help="Triangulation angle, for --occlusion.")
@click.option("--camera-side", type=click.Choice(["+y", "-y"]), default="+y", show_default=True,
              help="Camera side, for --occlusion.")
@click.option("--part", "part_name", type=click.Choice(zoo_names(), case_sensitive=False),
              help="A test part generated by code (scanner.zoo), instead of MODEL.")
def build_db(model, out, calibration_path, step_deg, force, sampling, symmetry, axis, scale, occlusion, angle_deg,
             camera_side, part_name):
    """Build the pose reference database of depth templates from a part's mesh (default: the bundled bolt).

    Before rendering it says the step it chose and why, the template count, the file size
    and the memory locate will need, and refuses (unless --force) a database over the budget.
    """
    from tqdm import tqdm

    from database.build import DatabaseConfig, build_database
    from scanner.shadows import Camera

    refuse_inputs_as_outputs([out], [model, calibration_path])
    mesh, name, declared = _load_model(model, scale, part_name)
    config = DatabaseConfig(
        step_deg=step_deg, sampling=sampling,
        symmetry=_parse_symmetry(symmetry, axis, declared),
        occlusion=Camera(angle_deg, 1 if camera_side == "+y" else -1) if occlusion else None)
    calibration = load_calibration(calibration_path) or Calibration()
    bar = None

    def check(plan) -> None:
        click.echo(f"build-db: {name}: {plan.step.reason}")
        click.echo(f"build-db: {plan.summary()}")
        problems = plan.problems()
        if problems and not force:
            raise UserError(f"build-db {name}: {plan.templates} templates at {plan.step.step_deg:g} deg: "
                            f"{'; '.join(problems)}; add --force to build it anyway, or choose a coarser --step")
        for problem in problems:
            click.echo(f"build-db: --force: building anyway: {problem}")

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(desc="build-db", unit="template", total=total)
        bar.update(done)

    try:
        db = build_database(mesh, calibration, config, part_name=name, progress=progress, check=check)
    finally:
        if bar is not None:
            bar.close()
    try:
        db.save(out)
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    kind, step = db.header["sampling"]["kind"], db.header["sampling"]["step_deg"]
    click.echo(f"wrote {out}: {len(db)} templates of {name} ({kind}, {step:g} deg), "
               f"{db.template_shape[0]} x {db.template_shape[1]} px, symmetry {db.symmetry.describe()} "
               f"({db.header.get('symmetry_reason', 'given')}), {Path(out).stat().st_size / 1e6:.3g} MB")


@main.command("show-db")
@click.argument("db_path", metavar="DB", type=InputFile("database file"))
@click.option("-o", "--out", type=click.Path(dir_okay=False), help="PNG to write (default: DB.montage.png).")
@click.option("--count", default=64, show_default=True, type=click.IntRange(min=1),
              help="Templates to show, spread over the database.")
def show_db(db_path, out, count):
    """Write a PNG montage of a database's templates (as thesis Fig. 28)."""
    from database.montage import save_montage
    from database.store import TemplateDatabase

    out = Path(out) if out else Path(db_path).with_suffix(".montage.png")
    refuse_inputs_as_outputs([out], [db_path])
    db = TemplateDatabase.load(db_path)
    save_montage(db, out, count)
    click.echo(f"wrote {out}")


def _load_model(model: str | None, scale: float, part_name: str | None = None):
    """Mesh, name and declared symmetry (None: to be detected) of the part to build for."""
    from scanner.parts import bundled_bolt
    from scanner.zoo import zoo_part

    if model and part_name:
        raise UserError("give MODEL or --part, not both")
    if model is None:
        part = zoo_part(part_name) if part_name else bundled_bolt()
        return part.mesh, part.name, part.symmetry
    from database.mesh import load_mesh

    return load_mesh(model, scale), Path(model).stem, None


def _parse_symmetry(text: str, axis_text: str, declared):
    import numpy as np

    from scanner.parts import Symmetry

    try:  # a tuple parsed and checked by AXIS already, or the text of one
        axis = np.array(axis_text if isinstance(axis_text, tuple) else [float(a) for a in axis_text.split(",")])
    except ValueError:
        raise UserError(f"--axis must be three numbers like 0,0,1, got {axis_text!r}") from None
    if axis.shape != (3,) or not np.isfinite(axis).all() or not np.linalg.norm(axis) > 0:
        raise UserError(f"--axis must be three numbers, not all zero, like 0,0,1, got {axis_text!r}")
    axis = axis / np.linalg.norm(axis)
    text = text.strip().lower()
    if text == "auto":
        return declared  # None: detect from the mesh
    rotation, flipped = (text[:-len("+flip")], True) if text.endswith("+flip") else (text, False)
    flip = _flip_axis(axis) if flipped else None
    if rotation == "none" and not flipped:
        return Symmetry(axis, 1)
    if rotation == "axial":
        return Symmetry(axis, 0, flip)
    if rotation.isdigit() and int(rotation) >= 1:
        return Symmetry(axis, int(rotation), flip)
    raise UserError("--symmetry must be auto, none, axial or a fold number n >= 1, each but none perhaps with "
                    f"+flip (axial+flip, 6+flip), got {text!r}")


def _flip_axis(axis):
    """The flip of a --symmetry ...+flip: the half turn about the model's x axis, or y where x is the axis."""
    import numpy as np

    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    flip = helper - (helper @ axis) * axis
    return flip / np.linalg.norm(flip)


# --------------------------------------------------------------------------- registration
@main.command()
@click.argument("scans", nargs=-1, required=True, type=click.Path())
@click.option("--db", "db_path", required=True, type=InputFile("database file"), help="Database built by build-db.")
@click.option("--calibration", "calibration_path", type=InputFile("calibration file"),
              help="One calibration JSON for all scans (default: NAME.json beside each scan).")
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False),
              help="Results, one JSON line per scan (written as each scan finishes).")
@click.option("--overlay", "overlay_dir", type=click.Path(file_okay=False),
              help="Folder for a picture of each scan's segmentation and posed model.")
@click.option("--picks", default=1, show_default=True, type=click.IntRange(min=1),
              help="Picks to return per scan at most (more costs time).")
@click.option("--roi", default=None, type=ROI_MM,
              help="Region of interest x0,y0,x1,y1 in mm (default: the whole scan).")
@click.option("--camera-angle", type=ANGLE_DEG,
              help="Triangulation angle in degrees (default: read off each scan's shadows).")
@click.option("--camera-side", type=click.Choice(["+y", "-y"]), help="Camera side, with --camera-angle.")
@click.option("--gripper", "gripper_path", type=click.Path(dir_okay=False),
              help="Gripper JSON (DESIGN.md): a pick is then a part it can reach, and gains a grasp.")
@click.option("--pick-points", "pick_points_path", type=click.Path(dir_okay=False),
              help="Pick points JSON in the model frame, with --gripper (default: derived from the mesh).")
@click.option("--bin", "bin_path", type=click.Path(dir_okay=False),
              help="Bin JSON (DESIGN.md): its walls are never a part, nor in the gripper's way.")
@click.option("--workers", default=1, show_default=True, type=WORKERS,
              help="Scans located at once, each in its own process (lines still in input order).")
@click.option("--threads", default=1, show_default=True, type=THREADS,
              help="Threads of each scan's pools (BLAS, OpenCV, Open3D); 1 leaves the other cores to other scans.")
def locate(scans, db_path, calibration_path, out, overlay_dir, picks, roi, camera_angle, camera_side,
           gripper_path, pick_points_path, bin_path, workers, threads):
    """Find the best part to pick in each scan (files or folders) and write one JSON line per scan.

    Exits with status 1 if any scan failed (its line says why), 0 otherwise.
    """
    from dataclasses import replace

    from tqdm import tqdm

    from database.store import TemplateDatabase
    from registration.batch import WorkerSetup, locate_batch, scan_inputs, scan_paths
    from registration.locate import LocateConfig, Locator
    from registration.threads import pin_threads
    from scanner.shadows import Camera

    paths = scan_paths(scans)
    if not paths:
        raise UserError(f"no scans found in {' '.join(scans)}")
    inputs = [*scan_inputs(paths), db_path, calibration_path]
    overlays = [Path(overlay_dir) / f"{p.stem}.overlay.png" for p in paths] if overlay_dir else []
    refuse_inputs_as_outputs([out, *overlays], inputs)
    database = TemplateDatabase.load(db_path)
    from registration.grasp import cell_settings

    config = replace(LocateConfig.for_database(database), max_picks=picks, roi_mm=_parse_roi(roi),
                     **cell_settings(gripper_path, pick_points_path, bin_path))
    if camera_angle is not None or camera_side is not None:
        if camera_angle is None or camera_side is None:
            raise UserError("--camera-angle and --camera-side go together")
        config = replace(config, camera=Camera(camera_angle, 1 if camera_side == "+y" else -1))
    pin_threads(threads)
    workers = min(workers, len(paths))
    # with workers, each builds its own Locator from the database's file
    locator = Locator(database, config) if workers == 1 else WorkerSetup(db_path, config, threads)
    with tqdm(total=len(paths), desc="locate", unit="scan") as bar:
        def progress(record: dict) -> None:
            bar.set_postfix_str(f"{Path(record['scan']).name}: {record['status']}")
            bar.update(1)
        summary = locate_batch(paths, locator, out, load_calibration(calibration_path), overlay_dir, progress,
                               workers=workers, threads=threads)
    click.echo(f"wrote {out}: {summary.ok} with a pick, {summary.no_candidate} with nothing to pick, "
               f"{summary.error} failed" + (f", {summary.warned} with warnings" if summary.warned else ""))
    if summary.error:
        sys.exit(EXIT_FAILURES)


@main.command()
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), default="demo-output", show_default=True,
              help="Folder for the demo's scan, ground truth, overlay and result.")
@click.option("--seed", default=0, show_default=True, type=SEED, help="Seed of the simulated pile.")
def demo(out_dir, seed):
    """The main job on embedded defaults: simulate 15 bolts, build (or reuse) the database, locate the pick."""
    from tqdm import tqdm

    from registration.demo import run_demo

    bars = []  # a bar only if the database is built, not when the cache has it

    def progress(rendered: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc="database", unit="template", leave=False))
        bars[0].update(rendered)
    try:
        report = run_demo(out_dir, seed, progress=progress)
    finally:
        for bar in bars:
            bar.close()
    for line in report.lines():
        click.echo(line)


@main.command()
@click.argument("results", type=InputFile("results file"))
@click.option("--gt", "gt_dir", required=True, type=click.Path(file_okay=False),
              help="Folder with the scenes' ground truth (NAME.gt.json).")
@click.option("--summary", "summary_path", type=click.Path(dir_okay=False),
              help="JSON summary to write (default: RESULTS with .summary.json).")
@click.option("--confident", default=0.8, show_default=True, type=FRACTION,
              help="A pick at least this confident that is wrong counts as a false pick.")
@click.option("--quiet", is_flag=True, help="Print the summary table only, not every scan.")
def evaluate(results, gt_dir, summary_path, confident, quiet):
    """Compare the picks of a results file with the ground truth of simulated scenes."""
    from registration.evaluate import evaluate as run_evaluation
    from registration.evaluate import format_table, write_summary

    out = Path(summary_path) if summary_path else Path(results).with_suffix(".summary.json")
    gt_files = sorted(Path(gt_dir).glob("*.gt.json")) if Path(gt_dir).is_dir() else []
    refuse_inputs_as_outputs([out], [results, *gt_files])
    report = run_evaluation(results, gt_dir, confident=confident)
    table = format_table(report)
    if quiet:
        table = table[table.rfind("\n\n") + 2:] if "\n\n" in table else table
    click.echo(table)
    write_summary(report, out)
    click.echo(f"wrote {out}")


def _parse_roi(text: str | tuple | None):
    if text is None or isinstance(text, tuple):  # parsed and checked by ROI_MM already
        return text
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not (values[0] < values[2] and values[1] < values[3]):
        raise UserError(f"--roi must be x0,y0,x1,y1 in mm with x0 < x1 and y0 < y1, got {text!r}")
    return values


def _refuse_earlier_scans(folder: Path, force: bool) -> None:
    """Refuse to simulate into a folder that holds scans or ground truth already, unless forced."""
    from scanner.io import SCAN_SUFFIXES

    if force or not folder.is_dir():
        return
    earlier = sorted(p.name for p in folder.iterdir()
                     if p.name.endswith(".gt.json") or (p.suffix.lower() in SCAN_SUFFIXES and ".view." not in p.name))
    if earlier:
        shown = ", ".join(earlier[:3]) + (", ..." if len(earlier) > 3 else "")
        raise UserError(f"{folder}: holds {len(earlier)} scan file(s) already ({shown}); new scans would replace "
                        "some and leave others: choose an empty folder, or pass --force")


def _truth_outlines(truth: dict, calibration: Calibration, model: str | None):
    import numpy as np

    from scanner import style
    from scanner.parts import part_from_name
    from scanner.scene import instance_labels
    from scanner.show import Outline

    part = _load_part(model) if model else part_from_name(truth["part"])
    poses = np.array([r["pose"] for r in truth["instances"]])
    labels = instance_labels(part, poses, calibration)
    outlines = []
    for record in truth["instances"]:
        k = record["id"]
        if record["id"] == truth["topmost"]:
            line, label = style.TRUTH_TOPMOST, "topmost (ground truth)"
        elif record["pickable"]:
            line, label = style.TRUTH_FREE, "nothing lies on it"
        else:
            line, label = style.TRUTH_COVERED, "covered"
        outlines.append(Outline(labels == k, line, label, text=str(k)))
    return outlines


def _load_part(model: str | None, part_name: str | None = None):
    from scanner.parts import bundled_bolt
    from scanner.zoo import zoo_part

    if model and part_name:
        raise UserError("give --model or --part, not both")
    if part_name:
        return zoo_part(part_name)
    if model is None:
        return bundled_bolt()
    from database.mesh import load_part

    return load_part(model)


from .view import view as _view  # noqa: E402  (binpick view: a pick in 3-D)

main.add_command(_view)

from registration.serve import serve  # noqa: E402  (the pick server, issue 12)

main.add_command(serve)

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
