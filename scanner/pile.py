"""Physically settled piles of parts: MuJoCo drops parts into a bin and lets them settle.

Every part is a free body made of its convex pieces (MuJoCo collides the convex hull
of each mesh geom, so convex pieces collide exactly). The bin is a floor and four
walls. MuJoCo works in metres and kilograms; poses leave this module in the
scanner frame, in millimetres, as 4 x 4 model -> scanner matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .parts import Part

MM = 1e-3  # metres per millimetre
STAND_CLEARANCE_MM = 0.2  # standing parts start this far above the floor
PHYSICS_WALL_MM = 30.0  # the simulated walls are this thick, outward, whatever the scanned bin shows


@dataclass(frozen=True)
class Bin:
    """An open box standing on the scanner's reference plane, in the scanner frame (mm).

    Attributes
    ----------
    centre_mm : (float, float)
        Centre of the floor in x and y.
    inner_size_mm : (float, float)
        Inside width along x and y.
    floor_z_mm : float
        Height of the floor above the reference plane (raw value 0 means missing, so
        the floor sits above zero).
    wall_height_mm : float
        Height of the rim above the floor.
    wall_thickness_mm : float
    """

    centre_mm: tuple[float, float] = (50.0, 50.0)
    inner_size_mm: tuple[float, float] = (84.0, 84.0)
    floor_z_mm: float = 10.0
    wall_height_mm: float = 35.0
    wall_thickness_mm: float = 4.0

    @property
    def rim_z_mm(self) -> float:
        return self.floor_z_mm + self.wall_height_mm

    def floor_mesh(self) -> trimesh.Trimesh:
        """The floor slab, from the reference plane up to `floor_z_mm`, under the whole bin."""
        t = self.wall_thickness_mm
        size = (self.inner_size_mm[0] + 2 * t, self.inner_size_mm[1] + 2 * t, self.floor_z_mm)
        return _box(size, (*self.centre_mm, self.floor_z_mm / 2))

    def wall_meshes(self) -> list[trimesh.Trimesh]:
        """The four walls, standing on the floor: -x, +x, -y, +y."""
        (cx, cy), (wx, wy), t = self.centre_mm, self.inner_size_mm, self.wall_thickness_mm
        z = self.floor_z_mm + self.wall_height_mm / 2
        h = self.wall_height_mm
        return [
            _box((t, wy + 2 * t, h), (cx - wx / 2 - t / 2, cy, z)),
            _box((t, wy + 2 * t, h), (cx + wx / 2 + t / 2, cy, z)),
            _box((wx, t, h), (cx, cy - wy / 2 - t / 2, z)),
            _box((wx, t, h), (cx, cy + wy / 2 + t / 2, z)),
        ]

    def to_dict(self) -> dict:
        return {"centre_mm": list(self.centre_mm), "inner_size_mm": list(self.inner_size_mm),
                "floor_z_mm": self.floor_z_mm, "wall_height_mm": self.wall_height_mm,
                "wall_thickness_mm": self.wall_thickness_mm}

    @classmethod
    def from_dict(cls, data: dict, source: str = "bin") -> "Bin":
        """A bin from DESIGN.md's JSON form; every size finite and positive, or a `ValueError` naming `source`."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a bin is a JSON object with inner_size_mm, centre_mm, floor_z_mm, "
                             "wall_height_mm and wall_thickness_mm")
        unknown = sorted(set(data) - set(BIN_FIELDS))
        if unknown:
            raise ValueError(f"{source}: unknown bin field {unknown[0]!r}; known: {', '.join(BIN_FIELDS)}")
        values = {}
        for name, (size, default) in BIN_FIELDS.items():
            value = data.get(name, default)
            if value is None:
                raise ValueError(f"{source}: the bin needs {name}")
            try:
                array = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                array = np.array(np.nan)
            if array.shape != ((size,) if size > 1 else ()) or not np.isfinite(array).all():
                raise ValueError(f"{source}: {name} must be {'two numbers' if size > 1 else 'a number'}, "
                                 f"got {value!r}")
            positive = name != "centre_mm" and name != "floor_z_mm"
            if positive and not (array > 0).all():
                raise ValueError(f"{source}: {name} must be positive, got {value!r}")
            values[name] = tuple(float(v) for v in array) if array.ndim else float(array)
        return cls(**values)

    @classmethod
    def load(cls, path) -> "Bin":
        """Read a bin JSON file (DESIGN.md, "Bin, gripper and pick points")."""
        import json
        from pathlib import Path

        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not a bin JSON file ({exc})") from None
        return cls.from_dict(data, source=str(path))

    @classmethod
    def for_field_of_view(cls, extent_mm: tuple[float, float], floor_z_mm: float = 10.0,
                          wall_thickness_mm: float = 4.0, wall_height_mm: float = 35.0) -> "Bin":
        """The largest bin, walls included, that the scanner's field of view shows whole."""
        fx, fy = extent_mm
        margin = 2 * wall_thickness_mm + 2.0  # a little floor shows outside the walls
        return cls((fx / 2, fy / 2), (fx - margin, fy - margin), floor_z_mm, wall_height_mm, wall_thickness_mm)


# The bin's JSON fields: (number of values, default or None where required).
BIN_FIELDS = {"inner_size_mm": (2, None), "centre_mm": (2, None), "floor_z_mm": (1, None),
              "wall_height_mm": (1, None), "wall_thickness_mm": (1, 4.0)}


@dataclass(frozen=True)
class PileConfig:
    """How parts are dropped and when a pile counts as settled.

    Attributes
    ----------
    timestep_s : float
        MuJoCo integration step.
    contact_timeconst_s : float
        Stiffness of the contacts (MuJoCo's solref time constant, at least two steps):
        stiff enough that small steel parts do not sink into each other on impact.
    friction : float
        Sliding friction between parts and with the bin.
    drop_gap_mm : float
        Extra vertical gap between parts stacked for the drop, above one part diameter.
    settle_speed_mm_s : float
        The pile is settled once no part moves faster than this...
    settle_spin_deg_s : float
        ...nor turns faster than this.
    max_settle_s : float
        Simulated time after which a pile counts as settled anyway.
    resist_rolling : bool
        Whether contacts also resist spinning and rolling (MuJoCo's condim 6, with the
        torsional and rolling friction below), as real contact patches do: without,
        round parts (a dowel, a bushing on its side) roll and rock on their polygonal
        rims for seconds. Off by default, which keeps the bundled bolt's piles as they were.
    torsional_friction_mm : float
        Torsional friction (MuJoCo's, a length), with `resist_rolling`.
    rolling_friction_mm : float
        Rolling friction (MuJoCo's, a length), with `resist_rolling`.
    """

    timestep_s: float = 5e-4
    contact_timeconst_s: float = 2e-3
    friction: float = 0.5
    drop_gap_mm: float = 4.0
    settle_speed_mm_s: float = 2.0
    settle_spin_deg_s: float = 5.0
    max_settle_s: float = 4.0
    resist_rolling: bool = False
    torsional_friction_mm: float = 5.0
    rolling_friction_mm: float = 0.1


class Pile:
    """A pile of copies of one part in a bin, simulated by MuJoCo.

    Parameters
    ----------
    part : Part
    bin : Bin
    config : PileConfig, optional
    """

    def __init__(self, part: Part, bin: Bin | None = None, config: PileConfig | None = None):
        self.part = part
        self.bin = bin or Bin()
        self.config = config or PileConfig()
        self.poses = np.zeros((0, 4, 4))  # model -> scanner, mm
        self.settle_time_s = 0.0  # simulated time the last `settle` took

    def __len__(self) -> int:
        return len(self.poses)

    def drop(self, count: int, rng: np.random.Generator | int | None = 0, standing: int = 0) -> np.ndarray:
        """Drop `count` parts from random poses above the bin and let everything settle.

        Parameters
        ----------
        count : int
        rng : numpy Generator or seed
        standing : int
            How many of them are first stood upright on the floor (symmetry axis
            vertical, on the head or on the tip), as bolts the thesis excluded.

        Returns
        -------
        (n, 4, 4) ndarray
            All poses after settling.
        """
        if count < 0 or standing < 0 or standing > count:
            raise ValueError(f"need 0 <= standing <= count, got standing={standing}, count={count}")
        rng = np.random.default_rng(rng)
        nx, ny, _ = self._spawn_cells(self._standing_size_mm())
        if standing > nx * ny:
            raise ValueError(f"at most {nx * ny} parts can stand on the floor of this bin, asked for {standing}")
        cells = rng.permutation(nx * ny)[:standing]
        upright = [self._standing_pose(rng, cell) for cell in cells]
        falling = [self._falling_pose(rng, slot) for slot in range(count - standing)]
        self.poses = np.concatenate([self.poses, np.array(upright + falling).reshape(-1, 4, 4)])
        return self.settle()

    def remove(self, index: int) -> np.ndarray:
        """Take part `index` out of the bin (a pick) and let the rest settle again."""
        self.poses = np.delete(self.poses, index, axis=0)
        return self.settle()

    def settle(self) -> np.ndarray:
        """Simulate from the current poses until nothing moves; return the settled poses."""
        if len(self.poses) == 0:
            return self.poses
        model = self._compile()
        import mujoco

        data = mujoco.MjData(model)
        data.qpos[:] = np.concatenate([_pose_to_qpos(p) for p in self.poses])
        check_every = max(1, int(round(0.05 / self.config.timestep_s)))
        max_steps = int(self.config.max_settle_s / self.config.timestep_s)
        speed_limit = self.config.settle_speed_mm_s * MM
        spin_limit = math.radians(self.config.settle_spin_deg_s)
        for step in range(1, max_steps + 1):
            mujoco.mj_step(model, data)
            if step % check_every == 0:
                velocity = data.qvel.reshape(-1, 6)
                if np.abs(velocity[:, :3]).max() < speed_limit and np.abs(velocity[:, 3:]).max() < spin_limit:
                    break
        self.settle_time_s = data.time
        self.poses = np.array([_qpos_to_pose(q) for q in data.qpos.reshape(-1, 7)])
        return self.poses

    # -- initial poses ------------------------------------------------------------------
    def _spawn_cells(self, size_mm: float | None = None) -> tuple[int, int, float]:
        """Columns and rows of a grid over the bin, and its pitch: one part (`size_mm`, by default
        its diameter) plus a gap."""
        pitch = (size_mm or self.part.diameter_mm) + self.config.drop_gap_mm
        nx, ny = (max(1, int(size // pitch)) for size in self.bin.inner_size_mm)
        return nx, ny, pitch

    def _standing_size_mm(self) -> float:
        """Width of the part across its symmetry axis: the footprint of a standing part."""
        axis = self.part.symmetry.axis / np.linalg.norm(self.part.symmetry.axis)
        v = self.part.mesh.vertices
        return 2.0 * float(np.linalg.norm(v - np.outer(v @ axis, axis), axis=1).max())

    def _drop_top_mm(self) -> float:
        """Height above the rim of the highest drop cell, for the parts dropped so far."""
        nx, ny, pitch = self._spawn_cells()
        return (len(self.poses) // (nx * ny) + 2) * pitch

    def _falling_pose(self, rng: np.random.Generator, slot: int) -> np.ndarray:
        """A random pose in drop cell `slot`: cells fill a layer over the bin, then the next layer up."""
        nx, ny, pitch = self._spawn_cells()
        layer, cell = divmod(slot, nx * ny)
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        pose[:2, 3] = self._cell_xy(cell, rng)
        pose[2, 3] = self.bin.rim_z_mm + pitch * (layer + 0.5)
        return pose

    def _cell_xy(self, cell: int, rng: np.random.Generator, size_mm: float | None = None) -> np.ndarray:
        """Centre of grid cell `cell` (see `_spawn_cells`), jittered within the gap between cells."""
        nx, ny, pitch = self._spawn_cells(size_mm)
        ix, iy = cell % nx, cell // nx
        centre = np.array(self.bin.centre_mm) + pitch * np.array([ix - (nx - 1) / 2, iy - (ny - 1) / 2])
        jitter = self.config.drop_gap_mm / 2
        return centre + rng.uniform(-jitter, jitter, 2)

    def _standing_pose(self, rng: np.random.Generator, cell: int) -> np.ndarray:
        axis = self.part.symmetry.axis / np.linalg.norm(self.part.symmetry.axis)
        up = 1.0 if rng.random() < 0.5 else -1.0  # on its tip (head up) or on its head
        align, _ = Rotation.align_vectors([[0, 0, up]], [axis])
        spin = Rotation.from_rotvec(axis * rng.uniform(0, 2 * math.pi))
        pose = np.eye(4)
        pose[:3, :3] = (align * spin).as_matrix()
        lowest = (self.part.mesh.vertices @ pose[:3, :3].T)[:, 2].min()
        pose[:2, 3] = self._cell_xy(cell, rng, self._standing_size_mm())
        pose[2, 3] = self.bin.floor_z_mm - lowest + STAND_CLEARANCE_MM
        return pose

    # -- MuJoCo model -----------------------------------------------------------------
    def _compile(self):
        import mujoco

        return mujoco.MjModel.from_xml_string(self._xml())

    def _xml(self) -> str:
        c = self.config
        pieces = self.part.pieces
        assets = "\n".join(
            f'<mesh name="piece{i}" vertex="{_floats(np.asarray(p.vertices) * MM)}"/>' for i, p in enumerate(pieces))
        geoms = "".join(f'<geom type="mesh" mesh="piece{i}" class="part"/>' for i in range(len(pieces)))
        bodies = "\n".join(f'<body name="part{k}"><freejoint/>{geoms}</body>' for k in range(len(self.poses)))
        # Physics-only bin: a half-space floor and thick, tall walls, so that nothing tunnels out.
        thick = Bin(self.bin.centre_mm, self.bin.inner_size_mm, self.bin.floor_z_mm,
                    self.bin.wall_height_mm + self._drop_top_mm(), PHYSICS_WALL_MM)
        statics = "\n".join(
            [f'<geom type="plane" size="0 0 1" pos="0 0 {self.bin.floor_z_mm * MM:.9g}"/>']
            + [f'<geom type="box" size="{_floats(np.asarray(m.extents) * MM / 2)}" '
               f'pos="{_floats(np.asarray(m.bounds).mean(axis=0) * MM)}"/>' for m in thick.wall_meshes()])
        density = self.part.density_kg_per_mm3 / MM**3
        friction = _floats([c.friction, c.torsional_friction_mm * MM, c.rolling_friction_mm * MM])
        return f"""
<mujoco model="pile">
  <option timestep="{c.timestep_s}" gravity="0 0 -9.81"/>
  <default>
    <geom friction="{friction}" solref="{c.contact_timeconst_s} 1"/>
    <default class="part"><geom density="{density}" condim="{6 if c.resist_rolling else 3}"/></default>
  </default>
  <asset>{assets}</asset>
  <worldbody>
    {statics}
    {bodies}
  </worldbody>
</mujoco>"""


def _box(size, centre) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=size)
    box.apply_translation(centre)
    return box


def _floats(values) -> str:
    return " ".join(f"{v:.9g}" for v in np.ravel(values))


def _pose_to_qpos(pose: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    return np.concatenate([pose[:3, 3] * MM, [w, x, y, z]])


def _qpos_to_pose(qpos: np.ndarray) -> np.ndarray:
    w, x, y, z = qpos[3:]
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    pose[:3, 3] = qpos[:3] / MM
    return pose
