"""A part made round about its axis: what templates are rendered from when the sampling takes it as round.

The thesis's grid leaves out the turn about the part's own axis, which is right for a
part of revolution. The bolt is nearly one: its head is a hexagon. Rendered as it is,
a template carries the head's hexagon at one turn only, and a bolt seen nearly from
above (where the head fills the view) then matches best a template whose tilt is
wrong but whose hexagon happens to lie right. Templates rendered from the part's
surface of revolution, whose every cross-section is the disc of the same area, carry
no turn at all; the turn is found afterwards, against the real mesh.
"""

from __future__ import annotations

import numpy as np
import trimesh

# Cross-sections are taken this far apart along the axis (mm) at the most...
SLICE_STEP_MM = 0.1
# ...and this close to every height where the outline changes (a vertex), on both sides.
SLICE_EDGE_MM = 1e-4
REVOLVE_SECTIONS = 96
# Profile points in line with their neighbours to within this (mm) are dropped.
COLLINEAR_MM = 1e-4


def section_area(mesh: trimesh.Trimesh, z: float) -> float:
    """Area of the cross-section of a closed mesh by the plane at height `z` (mm^2).

    Green's theorem over the cut's segments, each oriented by its face's outward normal.
    """
    from trimesh.intersections import mesh_plane

    lines, faces = mesh_plane(mesh, [0.0, 0.0, 1.0], [0.0, 0.0, z], return_faces=True)
    if len(lines) == 0:
        return 0.0
    start, end = lines[:, 0, :2], lines[:, 1, :2]
    direction = end - start
    outward = np.asarray(mesh.face_normals)[faces][:, :2]
    # counter-clockwise around the solid: the outward normal is the direction turned clockwise
    flip = direction[:, 1] * outward[:, 0] - direction[:, 0] * outward[:, 1] < 0
    start[flip], end[flip] = end[flip].copy(), start[flip].copy()
    return float(0.5 * np.sum(start[:, 0] * end[:, 1] - end[:, 0] * start[:, 1]))


def surface_of_revolution(mesh: trimesh.Trimesh, axis=(0.0, 0.0, 1.0)) -> trimesh.Trimesh:
    """The solid of revolution about `axis` (through the origin) whose cross-sections have the mesh's areas.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed mesh in its model frame.
    axis : (3,) array
        The axis it is nearly symmetric about.

    Returns
    -------
    trimesh.Trimesh
        Watertight, in the same frame.
    """
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    to_z = trimesh.geometry.align_vectors(axis, [0.0, 0.0, 1.0])
    upright = mesh.copy().apply_transform(to_z)
    heights = np.unique(np.round(upright.vertices[:, 2], 6))
    low, high = heights[0], heights[-1]
    levels = np.unique(np.concatenate([
        np.arange(low, high, SLICE_STEP_MM),
        heights[1:] - SLICE_EDGE_MM, heights[:-1] + SLICE_EDGE_MM]))
    levels = levels[(levels > low) & (levels < high)]
    radii = np.sqrt(np.maximum([section_area(upright, z) for z in levels], 0.0) / np.pi)
    # the profile from the bottom of the axis, out along the radii and back to the top of the axis
    profile = _without_collinear(np.vstack([[0.0, low], np.column_stack([radii, levels]), [0.0, high]]))
    solid = trimesh.creation.revolve(profile, sections=REVOLVE_SECTIONS)
    if solid.volume < 0:
        solid.invert()
    return solid.apply_transform(np.linalg.inv(to_z))


def _without_collinear(profile: np.ndarray) -> np.ndarray:
    """The profile polyline without the points that lie on the line through their neighbours."""
    keep = [0]
    for i in range(1, len(profile) - 1):
        a, b, c = profile[keep[-1]], profile[i], profile[i + 1]
        ab, ac = b - a, c - a
        if abs(ab[0] * ac[1] - ab[1] * ac[0]) / max(np.linalg.norm(ac), 1e-12) > COLLINEAR_MM:
            keep.append(i)
    keep.append(len(profile) - 1)
    return profile[keep]
