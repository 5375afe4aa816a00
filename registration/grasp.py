"""A pick the gripper can make: a pose is not a pick until the gripper reaches the part unhindered.

    posed part ──pick points──▶ tool frames (approach, turn) ──swept gripper vs scan, bin──▶ grasp

The gripper (a suction cup or a parallel-jaw gripper, in its tool frame: z is the
approach, the TCP at the origin) comes down along its approach from above the scene
to a pick point on the part. Its swept volume is then a prism (one per body of the
gripper) running from the TCP back up along the approach without end: whatever
carries the gripper is taken to be no wider than it. The scan's height field stands
for solid columns from each pixel's height down; a column meets a prism where its top
is above the prism's lowest point on that vertical line (`lowest_on_verticals`,
exact for a tilted approach). The bin's walls, when the bin is known, are columns too;
without a bin, a rim the scan shows is in the height field anyway. Pixels the scanner
did not measure are not obstacles: a laser or camera shadow hides only what is lower
than the line of sight over what casts it, and what casts it is measured.

- Anything but the picked part must keep out of the swept volume grown by a
  clearance (`GraspConfig.min_clearance_mm`). The clearance found is the largest
  growth (cup radius or box sides and reach, all by the same margin) that keeps the
  sweep free, so for a vertical approach an obstacle at lateral distance d that
  stands h below the TCP allows max(d, h).
- The picked part itself may be where the gripper is meant to touch it: inside a
  suction cup's mouth (up to `seal_mm` into it), or between the jaws; it must not
  stand under a finger or reach the jaws' palm. A suction cup's mouth must also lie on
  the part's face (`min_seal` of its lip within `seal_mm`).
- An approach from below, or steeper than `max_tilt_deg` from vertical, is refused.
- A pick point with a free turn is tried every `turn_step_deg` about its approach
  (over the gripper's own symmetry: none to search for a cup, 180 deg for jaws).

Pick points are given in the model frame, or derived from the mesh
(`default_pick_points`): for a suction cup, the centres of the part's large flat faces
(every facet of at least `FACE_AREA_FRACTION` of the largest, centre snapped onto the
face), approach along the inward normal; on the bolt that is the head's top face, its
bearing face, its six flats and the shank's end. For a parallel gripper on the bolt:
across the shank, half-way along it, from every `SHANK_STEP_DEG` around the axis, and
across the head's flats from above its top; on any other mesh: across pairs of opposite
flat faces no farther apart than the opening, from every `ANTIPODAL_STEP_DEG` around
their normal.

Among the pick points and turns that are free, the grasp with the most clearance is
chosen (the less tilted on a tie).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import ndimage

from scanner.calibration import Calibration
from scanner.pile import Bin
from scanner.scan import pixel_coordinates

from .pose import kuka_abc_deg
from .verify import edge_heights

EPS = 1e-9
FACE_AREA_FRACTION = 0.15  # a flat face at least this fraction of the largest one gets a pick point
MAX_FACE_POINTS = 12
SHANK_STEP_DEG = 15.0      # across-the-shank approaches, every this many degrees about the bolt's axis
ANTIPODAL_DEG = 5.0        # two faces this close to opposite are a pair the jaws can close on
ANTIPODAL_STEP_DEG = 30.0  # approaches about a pair's normal
APPROACH_DRAWN_PX = 12     # pictures draw the approach from this many pixels' height above the TCP
BOLT_NAME = re.compile(r"M\d+(?:\.\d+)?x\d+(?:\.\d+)?", re.IGNORECASE)


# --------------------------------------------------------------------------- the gripper
@dataclass(frozen=True)
class Prism:
    """A body of the gripper in the tool frame: a disc or a rectangle in x-y, from its front face at
    z = `front_mm` back (toward -z, up the approach) without end.

    Attributes
    ----------
    front_mm : float
    centre_mm : (float, float)
    radius_mm : float or None
        A disc of this radius...
    half_size_mm : (float, float) or None
        ...or a rectangle of these half sizes along x and y.
    """

    front_mm: float
    centre_mm: tuple[float, float] = (0.0, 0.0)
    radius_mm: float | None = None
    half_size_mm: tuple[float, float] | None = None

    def outline(self, segments: int = 48) -> np.ndarray:
        """(N, 2) outline in the tool's x-y plane, for pictures."""
        cx, cy = self.centre_mm
        if self.radius_mm is not None:
            t = np.linspace(0, 2 * np.pi, segments, endpoint=False)
            return np.column_stack([cx + self.radius_mm * np.cos(t), cy + self.radius_mm * np.sin(t)])
        hx, hy = self.half_size_mm
        return np.array([[cx - hx, cy - hy], [cx + hx, cy - hy], [cx + hx, cy + hy], [cx - hx, cy + hy]])


class Gripper:
    """A gripper in its tool frame (mm; z = approach, TCP at the origin); DESIGN.md's JSON form.

    `Gripper.from_dict` / `Gripper.load` return a `SuctionCup` or a `ParallelJaw`.
    """

    kind: str = ""
    turn_period_deg: float = 360.0  # turns about the approach that change the gripper

    @property
    def reach_mm(self) -> float:
        """Radius about the approach axis that holds the gripper's cross-section at any turn."""
        raise NotImplementedError

    def scene_sweep(self) -> list[Prism]:
        """The bodies that nothing but the part may enter."""
        raise NotImplementedError

    def part_sweep(self, seal_mm: float) -> list[Prism]:
        """The bodies the picked part itself may not enter."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        raise NotImplementedError

    @classmethod
    def from_dict(cls, data, source: str = "gripper") -> "Gripper":
        """A gripper from its JSON form; a `ValueError` names `source` and the bad field."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a gripper is a JSON object with a \"kind\" "
                             f"({' or '.join(repr(k) for k in GRIPPER_KINDS)})")
        kind = data.get("kind")
        if kind not in GRIPPER_KINDS:
            raise ValueError(f"{source}: gripper kind must be {' or '.join(repr(k) for k in GRIPPER_KINDS)}, "
                             f"got {kind!r}")
        gripper_class = GRIPPER_KINDS[kind]
        fields = gripper_class.FIELDS
        unknown = sorted(set(data) - set(fields) - {"kind"})
        if unknown:
            raise ValueError(f"{source}: unknown field {unknown[0]!r} for a {kind} gripper; "
                             f"known: kind, {', '.join(fields)}")
        values = {}
        for name, size in fields.items():
            if name not in data:
                raise ValueError(f"{source}: a {kind} gripper needs {name!r}")
            values[name] = _positive(data[name], size, f"{source}: {name}")
        return gripper_class(**values)

    @classmethod
    def load(cls, path) -> "Gripper":
        """Read a gripper JSON file."""
        return cls.from_dict(_read_json(path, "gripper"), source=str(path))

    def save(self, path) -> Path:
        from scanner.files import write_text_atomic

        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1) + "\n")


@dataclass(frozen=True)
class SuctionCup(Gripper):
    """A suction cup or magnet: a cylinder of `radius_mm` along the approach, its mouth at the TCP.

    `length_mm` is the cup's own length (drawn, and written back); the sweep runs on
    above it, since the arm carrying the cup comes down the same line.
    """

    radius_mm: float
    length_mm: float
    kind = "suction"
    turn_period_deg = 0.0  # round: no turn to search
    FIELDS = {"radius_mm": 1, "length_mm": 1}

    @property
    def reach_mm(self) -> float:
        return self.radius_mm

    def scene_sweep(self) -> list[Prism]:
        return [Prism(0.0, radius_mm=self.radius_mm)]

    def part_sweep(self, seal_mm: float) -> list[Prism]:
        # the part may press into the lip by seal_mm; beyond that it stands in the cup's way
        return [Prism(-seal_mm, radius_mm=self.radius_mm)]

    def to_dict(self) -> dict:
        return {"kind": self.kind, "radius_mm": self.radius_mm, "length_mm": self.length_mm}


@dataclass(frozen=True)
class ParallelJaw(Gripper):
    """Two fingers closing along the tool x, open `opening_mm` apart (inner faces), each
    `finger_mm` = (thickness along x, width along y, length along z); the fingertips at the
    TCP's height, the palm above the fingers as wide as both."""

    opening_mm: float
    finger_mm: tuple[float, float, float]
    kind = "parallel"
    turn_period_deg = 180.0  # the jaws look the same turned half way round
    FIELDS = {"opening_mm": 1, "finger_mm": 3}

    @property
    def half_width_mm(self) -> float:
        return self.opening_mm / 2 + self.finger_mm[0]

    @property
    def reach_mm(self) -> float:
        return math.hypot(self.half_width_mm, self.finger_mm[1] / 2)

    def scene_sweep(self) -> list[Prism]:
        # fingers and the gap between them: another part between the jaws would be gripped too
        return [Prism(0.0, half_size_mm=(self.half_width_mm, self.finger_mm[1] / 2))]

    def part_sweep(self, seal_mm: float) -> list[Prism]:
        thickness, width, length = self.finger_mm
        offset = self.opening_mm / 2 + thickness / 2
        fingers = [Prism(0.0, (side * offset, 0.0), half_size_mm=(thickness / 2, width / 2)) for side in (-1, 1)]
        return fingers + [Prism(-length, half_size_mm=(self.half_width_mm, width / 2))]

    def to_dict(self) -> dict:
        return {"kind": self.kind, "opening_mm": self.opening_mm, "finger_mm": list(self.finger_mm)}


GRIPPER_KINDS = {"suction": SuctionCup, "parallel": ParallelJaw}


# --------------------------------------------------------------------------- pick points
@dataclass(frozen=True)
class PickPoint:
    """Where and how to grip the part, in the model frame (mm).

    Attributes
    ----------
    position : (3,) ndarray
        The TCP at the pick: on the face for a cup, between the fingertips for jaws.
    approach : (3,) ndarray
        Unit direction the gripper moves in to reach it (the tool's z).
    free_turn : bool
        Any turn about the approach will do (searched); otherwise the tool's x is `x_axis`.
    x_axis : (3,) ndarray or None
        The tool's x (the jaws' closing direction) where the turn is not free; None: the
        model axis most across the approach.
    """

    position: np.ndarray
    approach: np.ndarray
    free_turn: bool = True
    x_axis: np.ndarray | None = None

    def to_dict(self) -> dict:
        data = {"position": np.round(self.position, 6).tolist(), "approach": np.round(self.approach, 6).tolist(),
                "free_turn": bool(self.free_turn)}
        if self.x_axis is not None:
            data["x_axis"] = np.round(self.x_axis, 6).tolist()
        return data

    @classmethod
    def from_dict(cls, data, source: str = "pick point") -> "PickPoint":
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a pick point is a JSON object with position, approach and free_turn")
        unknown = sorted(set(data) - set(PICK_POINT_FIELDS))
        if unknown:
            raise ValueError(f"{source}: unknown field {unknown[0]!r}; known: {', '.join(PICK_POINT_FIELDS)}")
        for name in ("position", "approach"):
            if name not in data:
                raise ValueError(f"{source}: a pick point needs {name!r}")
        position = _vector(data["position"], f"{source}: position")
        approach = _direction(data["approach"], f"{source}: approach")
        free_turn = data.get("free_turn", True)
        if not isinstance(free_turn, bool):
            raise ValueError(f"{source}: free_turn must be true or false, got {free_turn!r}")
        x_axis = data.get("x_axis")
        if x_axis is not None:
            x_axis = _direction(x_axis, f"{source}: x_axis")
            if abs(float(x_axis @ approach)) > 1 - 1e-6:
                raise ValueError(f"{source}: x_axis must not be parallel to the approach")
        return cls(position, approach, free_turn, x_axis)


PICK_POINT_FIELDS = ("position", "approach", "free_turn", "x_axis")


def pick_points_from_list(data, source: str = "pick points") -> list[PickPoint]:
    """Pick points from their JSON form (a non-empty list); a `ValueError` names the bad entry."""
    if not isinstance(data, list) or not data:
        raise ValueError(f"{source}: pick points are a non-empty JSON list of objects with position, approach "
                         "and free_turn")
    return [PickPoint.from_dict(item, f"{source}: pick point {k}") for k, item in enumerate(data)]


def load_pick_points(path) -> list[PickPoint]:
    """Read a pick-points JSON file (DESIGN.md, "Bin, gripper and pick points")."""
    return pick_points_from_list(_read_json(path, "pick points"), source=str(path))


def save_pick_points(points: list[PickPoint], path) -> Path:
    from scanner.files import write_text_atomic

    return write_text_atomic(path, json.dumps([p.to_dict() for p in points], indent=1) + "\n")


def default_pick_points(mesh, gripper: Gripper, part_name: str | None = None) -> list[PickPoint]:
    """Pick points derived from the mesh (the rule is in the module's description)."""
    if isinstance(gripper, ParallelJaw):
        if part_name and BOLT_NAME.fullmatch(part_name):
            return shank_pick_points(mesh)
        points = antipodal_pick_points(mesh, gripper.opening_mm)
        if not points:
            raise ValueError(f"{part_name or 'the part'}: no two opposite flat faces within the jaws' opening of "
                             f"{gripper.opening_mm:g} mm; give the pick points (--pick-points)")
        return points
    return face_pick_points(mesh)


def flat_faces(mesh) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """The mesh's flat faces, largest first: (triangle indices, area, outward normal).

    trimesh's facets (coplanar neighbours) and the single triangles in none.
    """
    faces = [(np.asarray(f), float(a), np.asarray(n)) for f, a, n in
             zip(mesh.facets, mesh.facets_area, mesh.facets_normal)]
    in_facet = np.zeros(len(mesh.faces), bool)
    for f, _, _ in faces:
        in_facet[f] = True
    faces += [(np.array([k]), float(mesh.area_faces[k]), mesh.face_normals[k]) for k in np.flatnonzero(~in_facet)]
    return sorted(faces, key=lambda face: -face[1])


def face_centre(mesh, triangles: np.ndarray) -> np.ndarray:
    """The point of a flat face nearest its area-weighted centroid (on the face even if it is not convex)."""
    from trimesh.triangles import closest_point

    corners = mesh.triangles[triangles]
    areas = mesh.area_faces[triangles]
    centroid = (corners.mean(axis=1) * areas[:, None]).sum(axis=0) / areas.sum()
    nearest = closest_point(corners, np.repeat(centroid[None], len(corners), axis=0))
    return nearest[np.argmin(np.linalg.norm(nearest - centroid, axis=1))]


def face_pick_points(mesh, area_fraction: float = FACE_AREA_FRACTION,
                     max_points: int = MAX_FACE_POINTS) -> list[PickPoint]:
    """A suction pick point at the centre of every large flat face, approach along its inward normal."""
    faces = flat_faces(mesh)
    if not faces:
        raise ValueError("the mesh has no flat face for a suction cup; give the pick points (--pick-points)")
    largest = faces[0][1]
    return [PickPoint(face_centre(mesh, triangles), -normal / np.linalg.norm(normal), True)
            for triangles, area, normal in faces[:max_points] if area >= area_fraction * largest]


def shank_pick_points(mesh, step_deg: float = SHANK_STEP_DEG) -> list[PickPoint]:
    """The bolt for jaws: across the shank, half-way between the head's bearing face and the tip, from
    all round; and across the head's flats from above its top.

    The bolt's axis is the model z, the head toward +z; the bearing face is its largest
    face looking down (-z), the flats are the head's faces looking sideways. Across the
    shank the jaws close along axis x approach; on the head, along a flat's normal.
    """
    axis = np.array([0.0, 0.0, 1.0])
    faces = flat_faces(mesh)
    down = [face for face in faces if face[2] @ axis < -1 + 1e-6]
    if not down:
        raise ValueError("the bolt's mesh has no bearing face under its head")
    bearing_z = float(mesh.vertices[mesh.faces[down[0][0]]][:, :, 2].mean())
    top_z = float(mesh.vertices[:, 2].max())
    middle = np.array([0.0, 0.0, (bearing_z + float(mesh.vertices[:, 2].min())) / 2])
    points = []
    for angle in np.radians(np.arange(0.0, 360.0, step_deg)):
        approach = -np.array([np.cos(angle), np.sin(angle), 0.0])
        points.append(PickPoint(middle, approach, False, np.cross(axis, approach)))
    head = np.array([0.0, 0.0, (bearing_z + top_z) / 2])
    flats = [face[2] for face in faces if abs(face[2] @ axis) < 1e-6 and face[1] >= FACE_AREA_FRACTION * faces[0][1]]
    seen: list[np.ndarray] = []
    for normal in flats:  # one pick point per pair of opposite flats
        if not any(abs(normal @ other) > 1 - 1e-6 for other in seen):
            seen.append(normal)
            points.append(PickPoint(head, -axis, False, normal / np.linalg.norm(normal)))
    return points


def antipodal_pick_points(mesh, opening_mm: float, step_deg: float = ANTIPODAL_STEP_DEG) -> list[PickPoint]:
    """Jaws closing on two opposite flat faces no farther apart than `opening_mm`, from all round their normal."""
    faces = [(face_centre(mesh, t), n / np.linalg.norm(n), a) for t, a, n in flat_faces(mesh)]
    points = []
    for i, (ci, ni, ai) in enumerate(faces):
        for cj, nj, aj in faces[i + 1:]:
            width = float((ci - cj) @ ni)
            lateral = np.linalg.norm((cj - ci) - ((cj - ci) @ ni) * ni)
            if (ni @ nj > -math.cos(math.radians(ANTIPODAL_DEG)) or not 0 < width <= opening_mm
                    or lateral > 0.5 * math.sqrt(min(ai, aj))):
                continue
            u = _perpendicular(ni)
            v = np.cross(ni, u)
            for angle in np.radians(np.arange(0.0, 360.0, step_deg)):
                points.append(PickPoint((ci + cj) / 2, np.cos(angle) * u + np.sin(angle) * v, False, ni))
    return points


# --------------------------------------------------------------------------- the check
@dataclass(frozen=True)
class GraspConfig:
    """Settings of the grasp check.

    Attributes
    ----------
    max_tilt_deg : float
        Approaches farther than this from straight down are refused.
    min_clearance_mm : float
        Least clearance between the swept gripper and anything but the picked part.
    max_clearance_mm : float
        The clearance search stops here: a grasp with more is reported with this.
    clearance_tol_mm : float
        Precision of the clearance found.
    turn_step_deg : float
        Step of the search over a free turn about the approach.
    seal_mm : float
        A suction cup's mouth must lie within this of the part's face, and the part may
        press this far into it.
    min_seal : float
        Least fraction of the pixels under the cup's lip on the part's face; 0 for a magnet,
        which needs no seal.
    seal_ring_mm : float
        Width of the lip: the outer ring of the mouth that must lie on the face.
    part_margin_px : int
        Scan pixels this close to the posed part's footprint, and at its height, are the part.
    """

    max_tilt_deg: float = 30.0
    min_clearance_mm: float = 1.0
    max_clearance_mm: float = 10.0
    clearance_tol_mm: float = 0.005
    turn_step_deg: float = 15.0
    seal_mm: float = 1.0
    min_seal: float = 0.9
    seal_ring_mm: float = 1.0
    part_margin_px: int = 1


@dataclass
class Grasp:
    """A pick the gripper can make.

    Attributes
    ----------
    tool_pose : (4, 4) ndarray
        Tool frame -> scanner frame at the pick: z along the approach, origin at the TCP.
    clearance_mm : float
        Margin between the swept gripper and anything but the part (at most `max_clearance_mm`).
    pick_point : int
        Index of the pick point used.
    turn_deg : float
        Turn about the approach from the pick point's reference.
    gripper : Gripper
    """

    tool_pose: np.ndarray
    clearance_mm: float
    pick_point: int
    turn_deg: float = 0.0
    gripper: Gripper | None = field(default=None, repr=False)

    @property
    def approach(self) -> np.ndarray:
        return self.tool_pose[:3, 2].copy()

    @property
    def xyz_mm(self) -> np.ndarray:
        return self.tool_pose[:3, 3].copy()

    @property
    def kuka_abc_deg(self) -> np.ndarray:
        return kuka_abc_deg(self.tool_pose)

    @property
    def tilt_deg(self) -> float:
        return tilt_deg(self.approach)

    def to_dict(self) -> dict:
        """DESIGN.md's ``grasp`` of a pick."""
        return {"tool_pose": np.round(self.tool_pose, 6).tolist(),
                "approach": np.round(self.approach, 6).tolist(),
                "clearance_mm": round(float(self.clearance_mm), 3),
                "pick_point": int(self.pick_point),
                "xyz_mm": np.round(self.xyz_mm, 4).tolist(),
                "kuka_abc_deg": np.round(self.kuka_abc_deg, 4).tolist()}


@dataclass
class NoGrasp:
    """Why no pick point of a part can be gripped.

    Attributes
    ----------
    reasons : list of (int, str)
        For each pick point, its index and why.
    """

    reasons: list[tuple[int, str]]

    @property
    def reason(self) -> str:
        """One line: the pick points grouped by reason (details in brackets told for the first of a group
        only), approaches out of reach last."""
        groups: dict[str, list[int]] = {}
        first: dict[str, str] = {}
        for index, text in self.reasons:
            key = re.sub(r" \(.*\)$", "", text)
            groups.setdefault(key, []).append(index)
            first.setdefault(key, text)
        ordered = sorted(groups.items(), key=lambda item: (item[0].startswith("the approach"), item[1][0]))
        return "no free grasp: " + "; ".join(f"{_indices(indices)}: {first[key] if len(indices) == 1 else key}"
                                             for key, indices in ordered)


def _indices(indices: list[int]) -> str:
    if len(indices) == 1:
        return f"pick point {indices[0]}"
    if len(indices) > 3:
        return f"{len(indices)} pick points"
    return "pick points " + ", ".join(map(str, indices))


def plan_grasp(pose: np.ndarray, heights: np.ndarray, part_heights: np.ndarray, calibration: Calibration,
               gripper: Gripper, pick_points: list[PickPoint], config: GraspConfig | None = None,
               bin: Bin | None = None, agree_mm: float = 0.5) -> Grasp | NoGrasp:
    """The free grasp with the most clearance over the pick points of a posed part, or why there is none.

    Parameters
    ----------
    pose : (4, 4) ndarray
        The part, model -> scanner.
    heights : (H, W) ndarray
        The scan's heights in mm (NaN: missing).
    part_heights : (H, W) ndarray
        The posed model seen from above (`PosedModel.heights`; NaN off the part).
    calibration : Calibration
    gripper : Gripper
    pick_points : list of PickPoint
    config : GraspConfig, optional
    bin : Bin, optional
        Its walls are obstacles even where the scan does not show them.
    agree_mm : float
        Scan pixels within this of the part's surface (or below it) are the part.
    """
    config = config or GraspConfig()
    obstacles = Obstacles.build(heights, part_heights, calibration, config, bin, agree_mm)
    best, reasons = None, []
    for index, point in enumerate(pick_points):
        found = grasp_at(pose, point, index, obstacles, gripper, config)
        if isinstance(found, str):
            reasons.append((index, found))
        elif best is None or (found.clearance_mm, -found.tilt_deg) > (best.clearance_mm, -best.tilt_deg):
            best = found
    return best if best is not None else NoGrasp(reasons)


@dataclass
class Columns:
    """Solid columns (x, y, top z) in mm that the swept gripper is checked against.

    Attributes
    ----------
    scene : (N, 3) ndarray
        Scan pixels that are not the picked part.
    wall : (M, 3) ndarray
        The bin's walls, sampled at the pixel pitch (empty without a bin).
    part : (K, 3) ndarray
        Scan pixels of the picked part.
    surface : (P, 3) ndarray
        Pixels with the posed model's height (NaN off the model), for a suction cup's seal.
    """

    scene: np.ndarray
    wall: np.ndarray
    part: np.ndarray
    surface: np.ndarray


@dataclass
class Obstacles:
    """The scan split into the picked part and the rest, on the pixel grid, and the bin's walls.

    Attributes
    ----------
    scene, part, surface : (H, W, 3) ndarray
        (x, y, z) of every pixel; z is NaN where the pixel is not an obstacle (`scene`),
        not the part (`part`), or off the posed model (`surface`, the model's heights).
    wall : (M, 3) ndarray
    pitch_mm : (float, float)
        Pixel pitch in x and y.
    top_mm : float
        The highest column.
    """

    scene: np.ndarray
    part: np.ndarray
    surface: np.ndarray
    wall: np.ndarray
    pitch_mm: tuple[float, float]
    top_mm: float

    @classmethod
    def build(cls, heights, part_heights, calibration, config: GraspConfig, bin: Bin | None,
              agree_mm: float) -> "Obstacles":
        x, y = pixel_coordinates(heights.shape, calibration)
        valid = np.isfinite(heights)
        footprint = np.isfinite(part_heights)
        part = np.zeros(heights.shape, bool)
        if footprint.any():
            near = ndimage.binary_dilation(footprint, iterations=config.part_margin_px) & valid
            part[near] = heights[near] <= edge_heights(part_heights)[near] + agree_mm
        pitch = (calibration.x_pitch_mm, calibration.y_pitch_mm)
        wall = bin_columns(bin, min(pitch)) if bin is not None else np.zeros((0, 3))
        top = max(float(np.nanmax(heights)) if valid.any() else -np.inf, bin.rim_z_mm if bin else -np.inf)
        return cls(np.stack([x, y, np.where(part, np.nan, heights)], axis=-1),
                   np.stack([x, y, np.where(part, heights, np.nan)], axis=-1),
                   np.stack([x, y, part_heights], axis=-1), wall, pitch, top)

    def near(self, tcp: np.ndarray, approach: np.ndarray, radius_mm: float) -> Columns:
        """The columns in the box that a sweep of `radius_mm` about the approach through `tcp` can reach."""
        # the axis, seen from above, runs from below the TCP up to the top of the scene
        up = approach / approach[2]
        start = tcp[:2] - radius_mm * up[:2]
        end = tcp[:2] + max(self.top_mm - tcp[2], 0.0) * up[:2]
        reach = radius_mm / abs(approach[2]) + radius_mm
        low, high = np.minimum(start, end) - reach, np.maximum(start, end) + reach
        rows, cols = self.scene.shape[:2]
        window = (slice(int(np.clip(np.floor(low[1] / self.pitch_mm[1]), 0, rows)),
                        int(np.clip(np.ceil(high[1] / self.pitch_mm[1]) + 1, 0, rows))),
                  slice(int(np.clip(np.floor(low[0] / self.pitch_mm[0]), 0, cols)),
                        int(np.clip(np.ceil(high[0] / self.pitch_mm[0]) + 1, 0, cols))))

        def finite(grid: np.ndarray) -> np.ndarray:
            flat = grid[window].reshape(-1, 3)
            return flat[np.isfinite(flat[:, 2])]
        wall = self.wall[np.all((self.wall[:, :2] >= low) & (self.wall[:, :2] <= high), axis=1)]
        return Columns(finite(self.scene), wall, finite(self.part), self.surface[window].reshape(-1, 3))


@lru_cache(maxsize=8)
def bin_columns(bin: Bin, spacing_mm: float) -> np.ndarray:
    """The tops of the bin's four walls as columns (x, y, rim z), every `spacing_mm`."""
    columns = []
    for wall in bin.wall_meshes():
        (x0, y0, _), (x1, y1, _) = wall.bounds
        gx = np.linspace(x0, x1, max(int(np.ceil((x1 - x0) / spacing_mm)) + 1, 2))
        gy = np.linspace(y0, y1, max(int(np.ceil((y1 - y0) / spacing_mm)) + 1, 2))
        xx, yy = np.meshgrid(gx, gy)
        columns.append(np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, bin.rim_z_mm)]))
    return np.vstack(columns)


def grasp_at(pose: np.ndarray, point: PickPoint, index: int, obstacles: Obstacles, gripper: Gripper,
             config: GraspConfig) -> Grasp | str:
    """The best turn of one pick point: a `Grasp`, or the reason it cannot be made."""
    rotation = pose[:3, :3]
    approach = rotation @ point.approach
    refusal = approach_refusal(approach, config.max_tilt_deg)
    if refusal:
        return refusal
    reference = rotation @ point.x_axis if point.x_axis is not None else None
    if point.free_turn and gripper.turn_period_deg > 0:
        turns = np.arange(0.0, gripper.turn_period_deg, config.turn_step_deg)
    else:
        turns = np.zeros(1)
    tcp = pose[:3, 3] + rotation @ point.position
    columns = obstacles.near(tcp, approach, gripper.reach_mm + config.max_clearance_mm)
    best, reasons = None, []
    for turn in turns:
        tool = tool_frame(tcp, approach, reference, turn)
        found = sweep_clearance(tool, gripper, columns, config)
        if isinstance(found, str):
            reasons.append(found)
        elif found < config.min_clearance_mm:
            reasons.append(f"less than {config.min_clearance_mm:g} mm clear ({found:.2f} mm)")
        elif best is None or found > best.clearance_mm:
            best = Grasp(tool, found, index, float(turn), gripper)
    if best is not None:
        return best
    return reasons[0] if len(set(reasons)) == 1 or len(turns) == 1 else f"every turn collides ({reasons[0]}, ...)"


def approach_refusal(approach: np.ndarray, max_tilt_deg: float) -> str | None:
    """Why a gripper cannot come in along `approach` (scanner frame), or None."""
    if approach[2] >= -EPS:
        return "the approach comes from below or the side"
    tilt = tilt_deg(approach)
    if tilt > max_tilt_deg:
        return f"the approach is more than {max_tilt_deg:g} deg from vertical ({tilt:.0f} deg)"
    return None


def tilt_deg(approach: np.ndarray) -> float:
    """Angle of an approach from straight down, in degrees."""
    approach = np.asarray(approach, float) / np.linalg.norm(approach)
    return float(np.degrees(np.arccos(np.clip(-approach[2], -1.0, 1.0))))


def tool_frame(tcp: np.ndarray, approach: np.ndarray, reference: np.ndarray | None, turn_deg: float) -> np.ndarray:
    """The tool pose: z along `approach`, x along `reference` (default: the scanner's x, or y) made
    perpendicular to it and turned by `turn_deg` about z."""
    z = approach / np.linalg.norm(approach)
    x = None
    for candidate in ([reference] if reference is not None else []) + [np.array([1.0, 0, 0]), np.array([0, 1.0, 0])]:
        across = candidate - (candidate @ z) * z
        if np.linalg.norm(across) > 1e-6:
            x = across / np.linalg.norm(across)
            break
    angle = math.radians(turn_deg)
    x = math.cos(angle) * x + math.sin(angle) * np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = tcp
    return pose


def sweep_clearance(tool: np.ndarray, gripper: Gripper, obstacles: Columns, config: GraspConfig) -> float | str:
    """The clearance of the gripper swept down to `tool` (mm), or what it runs into.

    In turn: the part itself in the gripper's way, another thing or the bin's wall in
    it, a suction cup's mouth off the part's face; then the clearance, by bisection
    over the columns that the sweep grown by `max_clearance_mm` reaches.
    """
    for prism in gripper.part_sweep(config.seal_mm):
        if intrudes(prism, tool, obstacles.part, 0.0).any():
            return "the part itself stands in the gripper's way"
    prisms = gripper.scene_sweep()
    columns = {"the bin's wall": obstacles.wall, "the scene": obstacles.scene}
    for name, points in columns.items():
        hit = np.zeros(len(points), bool)
        for prism in prisms:
            hit |= intrudes(prism, tool, points, 0.0)
        if hit.any():
            at = points[hit][np.argmax(points[hit][:, 2])]
            return f"the gripper runs into {name} (at {np.round(at, 1).tolist()} mm)"
    if isinstance(gripper, SuctionCup) and config.min_seal > 0:
        sealed = seal_fraction(tool, gripper.radius_mm, obstacles.surface, config.seal_mm, config.seal_ring_mm)
        if sealed < config.min_seal:
            return f"the cup's lip lies on the part's face over {sealed:.0%} of it only"
    near = np.vstack(list(columns.values()))
    grown = np.zeros(len(near), bool)
    for prism in prisms:
        grown |= intrudes(prism, tool, near, config.max_clearance_mm)
    near = near[grown]
    if not len(near):
        return config.max_clearance_mm
    low, high = 0.0, config.max_clearance_mm
    while high - low > config.clearance_tol_mm:
        middle = (low + high) / 2
        if any(intrudes(prism, tool, near, middle).any() for prism in prisms):
            high = middle
        else:
            low = middle
    return low


def intrudes(prism: Prism, tool: np.ndarray, columns: np.ndarray, grow_mm: float) -> np.ndarray:
    """(N,) bool: which solid columns (x, y, top z) reach into `prism` at `tool`, grown by `grow_mm`."""
    if not len(columns):
        return np.zeros(0, bool)
    return columns[:, 2] > lowest_on_verticals(prism, tool, columns[:, :2], grow_mm)


def lowest_on_verticals(prism: Prism, tool: np.ndarray, xy: np.ndarray, grow_mm: float = 0.0) -> np.ndarray:
    """(N,) lowest scanner z of the prism (grown by `grow_mm`) on the vertical lines through `xy`; inf off it.

    On the line (x, y, z) the tool coordinates are q(z) = a + z b, with b the scanner's
    up in the tool frame; each of the prism's bounds is an interval of z.
    """
    rotation, origin = tool[:3, :3], tool[:3, 3]
    base = np.column_stack([xy, np.zeros(len(xy))]) - origin
    a = base @ rotation                   # tool coordinates of (x, y, 0)
    b = rotation[2]                       # tool coordinates of the scanner's +z
    low = (prism.front_mm + grow_mm - a[:, 2]) / b[2]   # q_z <= front: b_z < 0 for an approach from above
    high = np.full(len(xy), np.inf)
    u = a[:, :2] - np.asarray(prism.centre_mm)
    d = b[:2]
    if prism.radius_mm is not None:
        radius = prism.radius_mm + grow_mm
        qa, qb, qc = d @ d, 2 * u @ d, (u * u).sum(axis=1) - radius ** 2
        if qa < EPS:
            low = np.where(qc <= 0, low, np.inf)
        else:
            discriminant = qb * qb - 4 * qa * qc
            root = np.sqrt(np.maximum(discriminant, 0.0))
            low = np.where(discriminant >= 0, np.maximum(low, (-qb - root) / (2 * qa)), np.inf)
            high = np.minimum(high, (-qb + root) / (2 * qa))
    else:
        for k, half in enumerate(np.asarray(prism.half_size_mm) + grow_mm):
            if abs(d[k]) < EPS:
                low = np.where(np.abs(u[:, k]) <= half, low, np.inf)
            else:
                z1, z2 = (-half - u[:, k]) / d[k], (half - u[:, k]) / d[k]
                low = np.maximum(low, np.minimum(z1, z2))
                high = np.minimum(high, np.maximum(z1, z2))
    return np.where(low <= high, low, np.inf)


def seal_fraction(tool: np.ndarray, radius_mm: float, surface: np.ndarray, seal_mm: float,
                  ring_mm: float) -> float:
    """Fraction of the pixels under a cup's lip (the outer `ring_mm` of its mouth) where the part's face
    lies within `seal_mm` of the mouth's plane.

    `surface` holds (x, y, model height) of pixels, NaN off the posed model.
    """
    if not len(surface):
        return 0.0
    rotation, origin = tool[:3, :3], tool[:3, 3]
    a = (np.column_stack([surface[:, :2], np.zeros(len(surface))]) - origin) @ rotation
    b = rotation[2]
    crossing = -a[:, 2] / b[2]            # where each vertical line meets the mouth's plane
    distance = np.linalg.norm(a[:, :2] + crossing[:, None] * b[:2], axis=1)
    lip = (distance <= radius_mm) & (distance >= radius_mm - ring_mm)
    if not lip.any():                     # a cup smaller than a pixel: the pixel under the TCP
        lip[np.argmin(distance)] = True
    face = surface[lip, 2]
    depth = a[lip, 2] + np.where(np.isfinite(face), face, np.inf) * b[2]
    return float((np.abs(depth) <= seal_mm).mean())


# --------------------------------------------------------------------------- wiring and pictures
def attach_grasp(estimate, heights: np.ndarray, part_heights: np.ndarray, calibration: Calibration,
                 config, database) -> bool:
    """Plan the grasp of an accepted `PoseEstimate` with the `LocateConfig`'s gripper; True if it can be picked.

    Sets ``estimate.grasp``, or ``estimate.no_grasp`` (the reason) where every pick point collides.
    Without `config.pick_points`, those of the database's mesh (`database_pick_points`).
    """
    points = config.pick_points or database_pick_points(database, config.gripper)
    found = plan_grasp(estimate.pose, heights, part_heights, calibration, config.gripper, list(points),
                       config.grasp or GraspConfig(), config.bin, config.verify.agree_mm)
    if isinstance(found, NoGrasp):
        estimate.no_grasp = found.reason
        return False
    estimate.grasp = found
    return True


def cell_settings(gripper_path=None, pick_points_path=None, bin_path=None) -> dict:
    """The `LocateConfig` fields ``gripper``, ``pick_points`` and ``bin`` from their JSON files (None: unset)."""
    if pick_points_path is not None and gripper_path is None:
        raise ValueError("pick points (--pick-points) need a gripper (--gripper)")
    settings = {}
    if gripper_path is not None:
        settings["gripper"] = Gripper.load(gripper_path)
    if pick_points_path is not None:
        settings["pick_points"] = tuple(load_pick_points(pick_points_path))
    if bin_path is not None:
        settings["bin"] = Bin.load(bin_path)
    return settings


_DERIVED: dict[tuple, list[PickPoint]] = {}


def database_pick_points(database, gripper: Gripper) -> list[PickPoint]:
    """`default_pick_points` of a database's part, derived once per mesh and gripper."""
    key = (database.header.get("mesh_sha256", id(database)), gripper)
    if key not in _DERIVED:
        _DERIVED[key] = default_pick_points(database.mesh, gripper, database.header.get("part"))
    return _DERIVED[key]


def grasp_outline_xy(grasp: Grasp) -> list[np.ndarray]:
    """The gripper's footprint at the pick, as (N, 2) polygons in the scanner's x-y (mm)."""
    polygons = []
    gripper = grasp.gripper
    prisms = gripper.part_sweep(0.0)[:2] if isinstance(gripper, ParallelJaw) else gripper.scene_sweep()
    for prism in prisms:
        outline = prism.outline()
        points = np.column_stack([outline, np.zeros(len(outline)), np.ones(len(outline))]) @ grasp.tool_pose.T
        polygons.append(points[:, :2])
    return polygons


def approach_xy(grasp: Grasp, calibration: Calibration) -> np.ndarray:
    """(x, y) in mm where the approach axis stands `APPROACH_DRAWN_PX` pixels' height above the TCP:
    the approach seen from above (the TCP itself for an approach straight down)."""
    rise = APPROACH_DRAWN_PX * max(calibration.x_pitch_mm, calibration.y_pitch_mm)
    return grasp.xyz_mm[:2] - rise * grasp.approach[:2] / max(abs(grasp.approach[2]), EPS)


def draw_grasp(ax, grasp: Grasp | None, calibration: Calibration, color: str = "orange") -> None:
    """Draw the gripper's footprint at the pick and its approach on a picture whose axes are in mm."""
    if grasp is None or grasp.gripper is None:
        return
    from matplotlib.patches import Polygon

    for polygon in grasp_outline_xy(grasp):
        ax.add_patch(Polygon(polygon, closed=True, fill=False, edgecolor=color, linewidth=1.2))
    tcp, start = grasp.xyz_mm, approach_xy(grasp, calibration)
    ax.annotate("", xy=(tcp[0], tcp[1]), xytext=(start[0], start[1]),
                arrowprops=dict(arrowstyle="->", color=color, linewidth=1.2))
    ax.scatter([tcp[0]], [tcp[1]], s=25, c=color, marker="o", label="grasp (TCP)")
    ax.text(tcp[0], tcp[1], f"  {grasp.clearance_mm:.1f} mm clear", color=color, fontsize=7, va="bottom")


# --------------------------------------------------------------------------- JSON helpers
def _read_json(path, what: str):
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} file not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a {what} JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a {what} JSON file ({exc})") from None


def _numbers(value, size: int, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = np.array(np.nan)
    if isinstance(value, bool) or array.shape != ((size,) if size > 1 else ()) or not np.isfinite(array).all():
        raise ValueError(f"{name} must be {f'{size} numbers' if size > 1 else 'a number'}, got {value!r}")
    return array


def _positive(value, size: int, name: str):
    array = _numbers(value, size, name)
    if not (array > 0).all():
        raise ValueError(f"{name} must be positive, got {value!r}")
    return tuple(float(v) for v in array) if size > 1 else float(array)


def _vector(value, name: str) -> np.ndarray:
    return _numbers(value, 3, name)


def _direction(value, name: str) -> np.ndarray:
    vector = _vector(value, name)
    norm = np.linalg.norm(vector)
    if not norm > 1e-9:
        raise ValueError(f"{name} must be a direction, not zero, got {value!r}")
    return vector / norm


def _perpendicular(vector: np.ndarray) -> np.ndarray:
    other = np.array([1.0, 0, 0]) if abs(vector[0]) < 0.9 else np.array([0, 1.0, 0])
    across = np.cross(vector, other)
    return across / np.linalg.norm(across)
