"""The pose reference database and its file: compressed arrays plus a JSON header.

One ``.npz`` file holds, for K templates on an (h, w) grid:

- ``rotations`` (K, 3, 3): model -> scanner rotation of each template;
- ``depth`` (K, h, w) float32 and ``mask`` (K, h, w) bool: the rendered heights;
- ``origin_px`` (K, 2): (row, col) where the model origin projects; ``origin_z`` (K,):
  its height above the template's base plane (see `database.render`);
- ``mesh_vertices``, ``mesh_faces``: the part itself, for refinement;
- ``header``: a JSON string with the format version, the mesh's SHA-256, the
  calibration, the sampling parameters, the symmetry, and a SHA-256 of the arrays,
  so that a file edited after it was written is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from scanner.calibration import Calibration
from scanner.parts import Symmetry

FORMAT_VERSION = 1
ARRAYS = ("rotations", "depth", "mask", "origin_px", "origin_z", "mesh_vertices", "mesh_faces")
# Pixel pitches that differ by less than this (relative) are the same pitch.
PITCH_RTOL = 1e-6


class DatabaseError(ValueError):
    """A database file that cannot be used; the message names the file and the problem."""


@dataclass
class TemplateDatabase:
    """Depth templates of one part over a set of orientations.

    Attributes
    ----------
    rotations : (K, 3, 3) ndarray
    depth : (K, h, w) float32 ndarray
    mask : (K, h, w) bool ndarray
    origin_px : (K, 2) ndarray
    origin_z : (K,) ndarray
    mesh_vertices : (V, 3) ndarray
    mesh_faces : (F, 3) ndarray
    calibration : Calibration
        The scanner calibration the templates were rendered for.
    header : dict
        Everything else: ``mesh_sha256``, ``part``, ``sampling``, ``symmetry`` (assumed by
        the sampling), ``mesh_symmetry`` (the mesh's own), ``occlusion``.
    """

    rotations: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    origin_px: np.ndarray
    origin_z: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    calibration: Calibration
    header: dict = field(default_factory=dict)
    source: str = "<database>"

    def __len__(self) -> int:
        return len(self.rotations)

    @property
    def template_shape(self) -> tuple[int, int]:
        return self.depth.shape[1:]

    @property
    def symmetry(self) -> Symmetry:
        return Symmetry.from_dict(self.header["symmetry"])

    @property
    def mesh_symmetry(self) -> Symmetry:
        """The mesh's exact symmetry (can be less than `symmetry`, which the sampling assumed)."""
        return Symmetry.from_dict(self.header.get("mesh_symmetry", self.header["symmetry"]))

    @property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.mesh_vertices, self.mesh_faces, process=False)

    @property
    def part_diameter_mm(self) -> float:
        return 2.0 * float(np.linalg.norm(self.mesh_vertices, axis=1).max())

    def check_calibration(self, calibration: Calibration, source: str = "scan") -> None:
        """Refuse a scan whose pixel pitch differs from the one the templates were rendered at."""
        mine, theirs = self.calibration, calibration
        for name, a, b in (("x pitch", mine.x_pitch_mm, theirs.x_pitch_mm),
                           ("y pitch", mine.y_pitch_mm, theirs.y_pitch_mm)):
            if not math.isclose(a, b, rel_tol=PITCH_RTOL):
                raise DatabaseError(
                    f"{self.source}: built for a {name} of {a:.6g} mm, but {source} has a {name} of {b:.6g} mm; "
                    "rebuild the database with this scanner's calibration (binpick build-db --calibration)")

    # -- file --------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the database as one compressed ``.npz`` file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self._arrays()
        header = dict(self.header, format_version=FORMAT_VERSION, calibration=self.calibration.to_dict(),
                      arrays_sha256=_arrays_sha256(arrays))
        with path.open("wb") as handle:  # a file handle keeps numpy from appending ".npz"
            np.savez_compressed(handle, header=np.array(json.dumps(header)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TemplateDatabase":
        """Read a database file, checking its version and its arrays' checksum."""
        path = Path(path)
        if not path.is_file():
            raise DatabaseError(f"{path}: database file not found")
        if not zipfile.is_zipfile(path):
            raise DatabaseError(f"{path}: not a binpick database (.npz archive), or a corrupt or truncated one")
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                if not isinstance(header, dict):
                    raise DatabaseError(f"{path}: the database header is not a JSON object")
                version = header.get("format_version")
                if version != FORMAT_VERSION:
                    raise DatabaseError(
                        f"{path}: database format version {version}, this binpick reads version {FORMAT_VERSION}; "
                        "rebuild it with binpick build-db")
                missing = [name for name in ARRAYS if name not in data.files]
                if missing:
                    raise DatabaseError(f"{path}: database lacks the array {missing[0]!r}")
                arrays = {name: data[name] for name in ARRAYS}
        except DatabaseError:
            raise
        except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError, json.JSONDecodeError) as exc:
            raise DatabaseError(f"{path}: not a binpick database, or a corrupt or truncated one "
                                f"({type(exc).__name__}: {exc})") from None
        if _arrays_sha256(arrays) != header.get("arrays_sha256"):
            raise DatabaseError(f"{path}: the arrays do not match the checksum in the header "
                                "(the file was changed after it was written); rebuild it")
        calibration = Calibration.from_dict(header.pop("calibration"), source=f"{path} (calibration)")
        for key in ("format_version", "arrays_sha256"):
            header.pop(key)
        return cls(**arrays, calibration=calibration, header=header, source=str(path))

    def _arrays(self) -> dict[str, np.ndarray]:
        return {name: np.ascontiguousarray(getattr(self, name)) for name in ARRAYS}


def _arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    digest = hashlib.sha256()
    for name in ARRAYS:
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()
