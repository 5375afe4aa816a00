"""Loading a part's CAD model (STL, ASCII or binary; OBJ and PLY through trimesh).

Units are millimetres. A file that is empty, not a mesh, or has non-finite vertices
is refused; a mesh that is not watertight, or whose size is implausible for
millimetres, loads with a warning. `scale` converts other units (1000 for metres).

A mesh whose origin lies far outside the part (a part modelled 1 m off its origin,
`MAX_ORIGIN_OFFSET`) is refused with a message: templates are rendered around the
model's origin, so they would span the whole offset (tens of GiB), and poses are
given for that origin. Re-centring would silently move the frame the poses are in;
the message says how far, and to move the origin onto the part.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import trimesh

from scanner.parts import Part, Symmetry

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf")
# A part a robot picks out of a bin measures between these, in mm.
PLAUSIBLE_SIZE_MM = (2.0, 1000.0)
# The origin may lie outside the part's bounding box by at most this many of the part's diameters.
MAX_ORIGIN_OFFSET = 1.0


class MeshError(ValueError):
    """A model file that is not a usable mesh; the message names the file."""


def load_mesh(path: str | Path, scale: float = 1.0) -> trimesh.Trimesh:
    """Read a triangle mesh in mm.

    Parameters
    ----------
    path : str or Path
    scale : float
        Factor to millimetres (1000 for a model in metres, 25.4 for inches).

    Returns
    -------
    trimesh.Trimesh

    Raises
    ------
    MeshError
        For a missing or empty file, one that holds no triangles, or non-finite vertices.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: model file not found")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: model file is empty")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{path}: unknown mesh format {path.suffix!r}; expected one of {', '.join(MESH_SUFFIXES)}")
    if not (np.isfinite(scale) and scale > 0):
        raise MeshError(f"{path}: scale must be a positive number, got {scale}")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on garbage input
        raise MeshError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: the file holds no triangles")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.isfinite(vertices).all():
        raise MeshError(f"{path}: the mesh has non-finite vertex coordinates")
    mesh = trimesh.Trimesh(vertices * scale, np.asarray(loaded.faces), process=True)
    check_origin(mesh, str(path))
    check_mesh(mesh, str(path))
    return mesh


def check_origin(mesh: trimesh.Trimesh, source: str = "mesh") -> None:
    """Raise `MeshError` if the origin lies farther outside the bounding box than `MAX_ORIGIN_OFFSET` diameters."""
    low, high = mesh.bounds
    diameter = float(np.linalg.norm(high - low))
    outside = float(np.linalg.norm(np.maximum(low, 0.0) + np.maximum(-high, 0.0)))  # origin to the box
    if diameter > 0 and outside > MAX_ORIGIN_OFFSET * diameter:
        centre = np.round((low + high) / 2, 3).tolist()
        raise MeshError(f"{source}: the model's origin lies {outside:.4g} mm from the part, which measures "
                        f"{diameter:.4g} mm across (its centre is at {centre} mm); templates and poses are "
                        "about the origin: move the origin onto the part in the CAD model")


def check_mesh(mesh: trimesh.Trimesh, source: str = "mesh") -> list[str]:
    """Warn (and return the warnings) about a mesh that is not watertight or not plausibly in mm."""
    warnings = []
    if not mesh.is_watertight:
        warnings.append(f"{source}: the mesh is not watertight; templates and physics may show holes")
    size = float(np.linalg.norm(mesh.extents))
    low, high = PLAUSIBLE_SIZE_MM
    if not low <= size <= high:
        hint = "metres? try --scale 1000" if size < low else "micrometres? try --scale 0.001"
        warnings.append(f"{source}: the mesh measures {size:.4g} mm across, implausible for a part in mm ({hint})")
    for warning in warnings:
        log.warning(warning)
    return warnings


def mesh_sha256(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of the mesh's geometry: the same for the same triangles whatever the file format or vertex order.

    Vertices are sorted, faces renumbered to match, each face turned (keeping its
    orientation) to start at its smallest index, and the faces sorted, before hashing.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    order = np.lexsort(vertices.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[np.asarray(mesh.faces, dtype=np.int64)]
    start = np.argmin(faces, axis=1)
    faces = np.stack([np.roll(face, -k) for face, k in zip(faces, start)]) if len(faces) else faces
    faces = faces[np.lexsort(faces.T[::-1])]
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(vertices[order]).tobytes())
    digest.update(np.ascontiguousarray(faces).tobytes())
    return digest.hexdigest()


def load_part(path: str | Path, scale: float = 1.0, symmetry: Symmetry | None = None) -> Part:
    """A `Part` from a mesh file, with convex pieces for the physics engine."""
    mesh = load_mesh(path, scale)
    return Part.from_mesh(mesh, name=Path(path).stem, symmetry=symmetry)
