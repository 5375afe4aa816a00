"""The pose reference database and its file: compact templates plus a JSON header.

One ``.npz`` file (an uncompressed zip of ``.npy`` arrays) holds, for K templates on an
(h, w) grid:

- ``rotations`` (K, 3, 3): model -> scanner rotation of each template;
- the templates, compact (`CompactTemplates`): each one cropped to the bounding box of
  its own footprint, the footprint bit-packed (``boxes``, ``areas``, ``bits``) and the
  heights of its pixels as integers at the scanner's z step (``heights``);
- ``origin_px`` (K, 2): (row, col) where the model origin projects; ``origin_z`` (K,):
  its height above the template's base plane (see `database.render`);
- ``mesh_vertices``, ``mesh_faces``: the part itself, for refinement;
- ``tree_parent``, ``tree_medoid``, optional: the tree of the templates' views that the rough
  search's ``search="tree"`` descends (`database.tree.ViewTree`), where it was built before saving;
- ``header``: a JSON string with the format version, the mesh's SHA-256, the
  calibration, the sampling parameters, the symmetry, and a SHA-256 over the header
  and every array, so that a file edited after it was written (its arrays, or its
  header by hand) is refused.

The members are stored, not deflated, so that the heights, the bulk of the file, are
memory-mapped at load rather than read: `locate` pages in only the templates it reads.
``np.load`` still reads the file as any ``.npz``.

Heights are rounded to the scanner's z step (``calibration.z_scale_mm``): a template
height differs from the rendered one by at most half a z step (0.005 mm at the thesis's
0.01 mm), below what the scanner itself can tell apart.
"""

from __future__ import annotations

import hashlib
import json
import math
import mmap
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from scanner.calibration import Calibration, CalibrationError
from scanner.files import atomic_output
from scanner.parts import Symmetry

from .tree import ViewTree, build_view_tree, view_features

FORMAT_VERSION = 2
TEMPLATE_ARRAYS = ("boxes", "areas", "bits", "heights")
ARRAYS = ("rotations", *TEMPLATE_ARRAYS, "origin_px", "origin_z", "mesh_vertices", "mesh_faces")
# The view tree's arrays (`ViewTree.parent`, `ViewTree.medoid`): in every file written since, not in older ones.
# Their SHA-256 is in the header (under TREE_KEY), which the file's checksum covers: a binpick from before
# the tree reads these files, and its checksum, as it did.
TREE_ARRAYS = ("tree_parent", "tree_medoid")
TREE_KEY = "view_tree"
# Arrays memory-mapped at load (where stored uncompressed); the others are small and read.
MAPPED_ARRAYS = ("bits", "heights")
# Keys every header must have (besides the checksum), with what they are.
HEADER_KEYS = {"format_version": "the store format version", "calibration": "the scanner calibration",
               "symmetry": "the part's symmetry", "sampling": "the orientation sampling",
               "part": "the part's name", "mesh_sha256": "the mesh's checksum",
               "template_shape": "the template grid", "z_step_mm": "the height quantization step"}
CHECKSUM_KEY = "sha256"
# Pixel pitches that differ by less than this (relative) are the same pitch.
PITCH_RTOL = 1e-6
# The checksum reads a mapped array this many bytes at a time, giving each chunk's pages back.
HASH_CHUNK_BYTES = 64 * 2**20
# Bytes of a zip member's local header before its name (PKWARE APPNOTE 4.3.7).
ZIP_LOCAL_HEADER_BYTES = 30
ZIP_LOCAL_SIGNATURE = b"PK\x03\x04"
# Bytes per pooled template pixel in registration's search index: [inner; depth; depth^2] and
# the outline, float32 (see `registration.rough.TemplateStack`), and at most as many again for the
# same pixels listed (`registration.rough.SparseTemplates`: an inner pixel's index, depth and squared
# depth, and both masks a bit a pixel); and per template besides.
SEARCH_BYTES_PER_COARSE_PX = 32
SEARCH_BYTES_PER_TEMPLATE = 80
# Working memory of one block of the coarse search, at most (see `registration.rough.coarse_search`).
SEARCH_BLOCK_BYTES_MAX = 256 * 2**20
# The coarse search pools templates by this factor (registration's `RoughConfig.coarse_factor`).
SEARCH_COARSE_FACTOR = 4
# Bytes a database takes per template besides its pixels: rotation, origin, box, area.
BYTES_PER_TEMPLATE = 9 * 8 + 2 * 8 + 8 + 4 * 4 + 4


class DatabaseError(ValueError):
    """A database file that cannot be used; the message names the file and the problem."""


def machine_memory_bytes() -> int:
    """Physical memory of the machine, or the cgroup limit of this process where lower."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit_file).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return int(total)


def format_bytes(count: float) -> str:
    """``12.3 MB`` / ``1.45 GB`` (decimal units, as file sizes are shown)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if count >= scale:
            return f"{count / scale:.3g} {unit}"
    return f"{int(count)} B"


def search_index_bytes(count: int, template_shape: tuple[int, int], coarse_factor: int = SEARCH_COARSE_FACTOR) -> int:
    """Bytes of the flattened, pooled templates the rough search keeps for `count` templates."""
    h, w = template_shape
    pooled = (h // coarse_factor) * (w // coarse_factor)
    return int(count * (SEARCH_BYTES_PER_COARSE_PX * pooled + SEARCH_BYTES_PER_TEMPLATE))


@dataclass(frozen=True, eq=False)
class CompactTemplates:
    """Depth templates stored compactly: each one's footprint box, bit-packed mask and quantized heights.

    Template k covers rows ``top:top + rows`` and columns ``left:left + cols`` of the
    (h, w) grid (``boxes[k]``); its footprint inside that box is bit-packed row-major
    (``np.packbits``) in ``bits``, and the heights of its ``areas[k]`` footprint pixels,
    in the same order, are integers in units of `z_step_mm` in ``heights``.

    Attributes
    ----------
    shape : (int, int)
        The template grid (h, w).
    z_step_mm : float
    boxes : (K, 4) int32 ndarray
        top, left, rows, cols.
    areas : (K,) int32 ndarray
        Footprint pixels.
    bits : (B,) uint8 ndarray
    heights : (N,) uint16 (or uint32) ndarray
    """

    shape: tuple[int, int]
    z_step_mm: float
    boxes: np.ndarray
    areas: np.ndarray
    bits: np.ndarray
    heights: np.ndarray
    bit_starts: np.ndarray = field(init=False, repr=False)
    height_starts: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        box_area = self.boxes[:, 2].astype(np.int64) * self.boxes[:, 3]
        object.__setattr__(self, "bit_starts", np.concatenate([[0], np.cumsum((box_area + 7) // 8)]))
        object.__setattr__(self, "height_starts", np.concatenate([[0], np.cumsum(self.areas, dtype=np.int64)]))
        # plain views of memory-mapped arrays: slicing a np.memmap costs more than reading the few bytes
        object.__setattr__(self, "_bits", self.bits.view(np.ndarray))
        object.__setattr__(self, "_heights", self.heights.view(np.ndarray))
        object.__setattr__(self, "_boxes", [tuple(int(v) for v in box) for box in self.boxes])

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, name).nbytes for name in TEMPLATE_ARRAYS))

    # -- building ---------------------------------------------------------------------
    @classmethod
    def from_dense(cls, depth: np.ndarray, mask: np.ndarray, z_step_mm: float) -> "CompactTemplates":
        """Compact (K, h, w) heights and masks; heights are rounded to `z_step_mm` (and clipped at 0)."""
        if not (np.isfinite(z_step_mm) and z_step_mm > 0):
            raise ValueError(f"the height quantization step must be a positive number of mm, got {z_step_mm}")
        k = len(mask)
        boxes = np.zeros((k, 4), np.int32)
        bits, heights = [], []
        top_code = 0
        for i in range(k):
            rows, cols = np.flatnonzero(mask[i].any(axis=1)), np.flatnonzero(mask[i].any(axis=0))
            if len(rows) == 0:
                continue
            box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            boxes[i] = (rows[0], cols[0], rows[-1] + 1 - rows[0], cols[-1] + 1 - cols[0])
            inside = mask[i][box]
            bits.append(np.packbits(inside.ravel()))
            code = np.rint(np.maximum(depth[i][box][inside], 0.0) / z_step_mm).astype(np.int64)
            top_code = max(top_code, int(code.max(initial=0)))
            heights.append(code)
        dtype = np.uint16 if top_code <= np.iinfo(np.uint16).max else np.uint32
        areas = np.asarray(mask.reshape(k, -1).sum(axis=1), np.int32)
        return cls(tuple(int(s) for s in mask.shape[1:]), float(z_step_mm), boxes, areas,
                   np.concatenate(bits) if bits else np.zeros(0, np.uint8),
                   np.concatenate(heights).astype(dtype) if heights else np.zeros(0, dtype))

    @classmethod
    def concatenate(cls, parts: list["CompactTemplates"]) -> "CompactTemplates":
        """One store of the templates of `parts`, in order (all on the same grid and z step)."""
        if not parts:
            raise ValueError("no templates to concatenate")
        dtype = np.result_type(*(p.heights.dtype for p in parts))
        return cls(parts[0].shape, parts[0].z_step_mm, np.concatenate([p.boxes for p in parts]),
                   np.concatenate([p.areas for p in parts]), np.concatenate([p.bits for p in parts]),
                   np.concatenate([p.heights.astype(dtype, copy=False) for p in parts]))

    # -- reading ----------------------------------------------------------------------
    def cropped(self, k: int) -> tuple[tuple[int, int], np.ndarray, np.ndarray]:
        """Template `k` in its own box: (top, left), heights (rows, cols) float32 (0 off the mask), mask."""
        top, left, rows, cols = self._boxes[k]
        mask = np.unpackbits(self._bits[self.bit_starts[k]:self.bit_starts[k + 1]], count=rows * cols)
        mask = mask.view(bool).reshape(rows, cols)
        depth = np.zeros((rows, cols), np.float32)
        codes = self._heights[self.height_starts[k]:self.height_starts[k + 1]]
        depth[mask] = codes.astype(np.float32) * np.float32(self.z_step_mm)
        return (top, left), depth, mask

    def template(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Template `k` on the full grid: heights (h, w) float32, mask (h, w) bool."""
        (top, left), d, m = self.cropped(k)
        depth = np.zeros(self.shape, np.float32)
        mask = np.zeros(self.shape, bool)
        depth[top:top + d.shape[0], left:left + d.shape[1]] = d
        mask[top:top + m.shape[0], left:left + m.shape[1]] = m
        return depth, mask

    def dense(self, index) -> tuple[np.ndarray, np.ndarray]:
        """Templates `index` (ints, a slice or a boolean mask) on the full grid: heights (n, h, w) float32, masks."""
        chosen = np.arange(len(self))[index]
        chosen = np.atleast_1d(chosen)
        depth = np.zeros((len(chosen), *self.shape), np.float32)
        mask = np.zeros((len(chosen), *self.shape), bool)
        for n, k in enumerate(chosen):
            (top, left), d, m = self.cropped(int(k))
            depth[n, top:top + d.shape[0], left:left + d.shape[1]] = d
            mask[n, top:top + m.shape[0], left:left + m.shape[1]] = m
        return depth, mask

    def chunks(self, templates_per_chunk: int):
        """``(first, depth, mask)`` of consecutive chunks of templates on the full grid."""
        for first in range(0, len(self), max(1, templates_per_chunk)):
            depth, mask = self.dense(slice(first, first + templates_per_chunk))
            yield first, depth, mask

    def release(self) -> None:
        """Give the pages of memory-mapped arrays back to the system (they are read again when needed)."""
        for name in MAPPED_ARRAYS:
            release_pages(getattr(self, name))

    def check(self, source: str) -> None:
        """Refuse arrays that do not describe templates on the grid (a corrupt or crafted file)."""
        h, w = self.shape
        k = len(self.boxes)
        problems = []
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 4 or self.areas.shape != (k,):
            problems.append(f"boxes {self.boxes.shape} and areas {self.areas.shape} do not match")
        else:
            top, left, rows, cols = self.boxes.T.astype(np.int64)
            if (top < 0).any() or (left < 0).any() or (rows < 0).any() or (cols < 0).any() \
                    or (top + rows > h).any() or (left + cols > w).any():
                problems.append(f"a template's box lies outside the {h} x {w} grid")
            if (self.areas < 0).any() or (self.areas > rows * cols).any():
                problems.append("a template has more footprint pixels than its box")
            if self.bit_starts[-1] != len(self.bits) or self.height_starts[-1] != len(self.heights):
                problems.append(f"{len(self.bits)} mask bytes and {len(self.heights)} heights, "
                                f"but the boxes and areas call for {self.bit_starts[-1]} and {self.height_starts[-1]}")
        if problems:
            raise DatabaseError(f"{source}: the templates are inconsistent ({problems[0]}); rebuild the database")


class TemplateView:
    """The templates' heights or masks as a read-only (K, h, w) array, expanded on demand.

    ``view[k]``, ``view[[k1, k2]]`` and ``view[a:b]`` expand only those templates;
    ``np.asarray(view)`` expands all of them (K x h x w: avoid it for large databases).
    """

    def __init__(self, templates: CompactTemplates, what: str):
        self._templates, self._what = templates, what

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self._templates), *self._templates.shape)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.float32 if self._what == "depth" else bool)

    @property
    def ndim(self) -> int:
        return 3

    def __len__(self) -> int:
        return len(self._templates)

    def __getitem__(self, key):
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, (int, np.integer)):
            if not -len(self) <= key < len(self):
                raise IndexError(f"template {key} out of range for {len(self)} templates")
            depth, mask = self._templates.template(int(key) % len(self))
        else:
            depth, mask = self._templates.dense(key)
        chosen = depth if self._what == "depth" else mask
        return chosen[rest] if rest else chosen

    def __array__(self, dtype=None, copy=None):
        array = self[:]
        return array if dtype is None else array.astype(dtype)


@dataclass
class TemplateDatabase:
    """Depth templates of one part over a set of orientations.

    Attributes
    ----------
    rotations : (K, 3, 3) ndarray
    templates : CompactTemplates
        The heights and footprints; `depth` and `mask` show them as (K, h, w) arrays.
    origin_px : (K, 2) ndarray
    origin_z : (K,) ndarray
    mesh_vertices : (V, 3) ndarray
    mesh_faces : (F, 3) ndarray
    calibration : Calibration
        The scanner calibration the templates were rendered for.
    header : dict
        Everything else: ``mesh_sha256``, ``part``, ``sampling``, ``symmetry`` (assumed by
        the sampling), ``mesh_symmetry`` (the mesh's own), ``occlusion``.
    tree : ViewTree or None
        The templates grouped by how alike their views are (`database.tree`), once built
        (`view_tree`) or read from the file.
    """

    rotations: np.ndarray
    templates: CompactTemplates
    origin_px: np.ndarray
    origin_z: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    calibration: Calibration
    header: dict = field(default_factory=dict)
    source: str = "<database>"
    tree: ViewTree | None = None

    @classmethod
    def from_dense(cls, rotations, depth, mask, origin_px, origin_z, mesh_vertices, mesh_faces,
                   calibration: Calibration, header: dict | None = None) -> "TemplateDatabase":
        """A database of (K, h, w) heights and masks, stored compactly at the calibration's z step."""
        templates = CompactTemplates.from_dense(depth, mask, calibration.z_scale_mm)
        return cls(rotations, templates, origin_px, origin_z, mesh_vertices, mesh_faces, calibration,
                   dict(header or {}))

    def __len__(self) -> int:
        return len(self.rotations)

    @property
    def depth(self) -> TemplateView:
        """Heights above each template's base plane, (K, h, w) float32, 0 off the mask; expanded on demand."""
        return TemplateView(self.templates, "depth")

    @property
    def mask(self) -> TemplateView:
        """Where each template shows the part, (K, h, w) bool; expanded on demand."""
        return TemplateView(self.templates, "mask")

    @property
    def template_shape(self) -> tuple[int, int]:
        return self.templates.shape

    @property
    def template_areas(self) -> np.ndarray:
        """Footprint pixels of each template, (K,)."""
        return self.templates.areas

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

    def view_tree(self) -> ViewTree:
        """The tree of the templates' views: the stored one, else built now (once) and kept."""
        if self.tree is None:
            self.tree = build_view_tree(view_features(self.templates))
        return self.tree

    def search_bytes(self, coarse_factor: int = SEARCH_COARSE_FACTOR) -> int:
        """Bytes of the flattened templates the rough search builds from this database."""
        return search_index_bytes(len(self), self.template_shape, coarse_factor)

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
        """Write the database as one uncompressed ``.npz`` file, through a temporary file renamed into place."""
        path = Path(path)
        arrays = self._arrays()
        header = self._file_header()
        header[CHECKSUM_KEY] = database_sha256(header, arrays)
        with atomic_output(path) as handle:  # a file handle keeps numpy from appending ".npz"
            np.savez(handle, header=np.array(json.dumps(header)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TemplateDatabase":
        """Read a database file, checking its version, its header and its checksum; the heights are memory-mapped."""
        path = Path(path)
        if not path.is_file():
            raise DatabaseError(f"{path}: database file not found")
        if not zipfile.is_zipfile(path):
            raise DatabaseError(f"{path}: not a binpick database (.npz archive), or a corrupt or truncated one")
        try:
            with zipfile.ZipFile(path) as archive:
                members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
                if "header" not in members:
                    raise DatabaseError(f"{path}: not a binpick database (it has no header)")
                header = read_header(path, _read_member(archive, members["header"]))
                missing = [name for name in ARRAYS if name not in members]
                if missing:
                    raise DatabaseError(f"{path}: database lacks the array {missing[0]!r}")
                stored = ARRAYS + tuple(name for name in TREE_ARRAYS if name in members)
                arrays = {name: _open_member(path, archive, members[name], name in MAPPED_ARRAYS)
                          for name in stored}
        except DatabaseError:
            raise
        except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as exc:
            raise DatabaseError(f"{path}: not a binpick database, or a corrupt or truncated one "
                                f"({type(exc).__name__}: {exc})") from None
        checksum = header.pop(CHECKSUM_KEY)
        if database_sha256(header, arrays) != checksum:
            raise DatabaseError(f"{path}: the header or the arrays do not match the checksum "
                                "(the file was changed after it was written); rebuild it")
        try:
            calibration = Calibration.from_dict(header.pop("calibration"), source=f"{path} (calibration)")
        except CalibrationError as exc:
            raise DatabaseError(str(exc)) from None
        shape, z_step = tuple(header.pop("template_shape")), float(header.pop("z_step_mm"))
        header.pop("format_version")
        templates = CompactTemplates(shape, z_step, *(arrays.pop(name) for name in TEMPLATE_ARRAYS))
        templates.check(str(path))
        templates.release()  # the checksum read every page: give them back until the search reads them
        tree = read_tree(path, header.pop(TREE_KEY, None), [arrays.pop(name, None) for name in TREE_ARRAYS])
        database = cls(templates=templates, **arrays, calibration=calibration, header=header, source=str(path),
                       tree=tree)
        database._check_shapes()
        if tree is not None:
            if tree.templates != len(database):
                raise DatabaseError(f"{path}: the view tree has {tree.templates} templates, the database "
                                    f"{len(database)}; rebuild it")
            tree.check(str(path))
        return database

    def _file_header(self) -> dict:
        header = dict(self.header, format_version=FORMAT_VERSION, calibration=self.calibration.to_dict(),
                      template_shape=list(self.template_shape), z_step_mm=self.templates.z_step_mm)
        if self.tree is not None:
            header[TREE_KEY] = {"sha256": tree_sha256(self.tree), "inner_nodes": len(self.tree.medoid),
                                "depth": self.tree.depth()}
        return header

    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {name: getattr(self.templates, name) for name in TEMPLATE_ARRAYS}
        arrays.update({name: getattr(self, name) for name in ARRAYS if name not in TEMPLATE_ARRAYS})
        if self.tree is not None:
            arrays.update(tree_parent=self.tree.parent, tree_medoid=self.tree.medoid)
        return {name: np.ascontiguousarray(array) for name, array in arrays.items()}

    def _check_shapes(self) -> None:
        k = len(self.templates)
        expected = {"rotations": (k, 3, 3), "origin_px": (k, 2), "origin_z": (k,)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise DatabaseError(f"{self.source}: {name} has shape {getattr(self, name).shape}, "
                                    f"but there are {k} templates; rebuild the database")


def read_header(path: Path, value: np.ndarray) -> dict:
    """The header of a database file, checked for its version and its keys (named when missing)."""
    try:
        header = json.loads(str(value))
    except (json.JSONDecodeError, ValueError) as exc:
        raise DatabaseError(f"{path}: the database header is not JSON ({exc})") from None
    if not isinstance(header, dict):
        raise DatabaseError(f"{path}: the database header is not a JSON object")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise DatabaseError(
            f"{path}: database format version {version}, this binpick reads version {FORMAT_VERSION}; "
            "rebuild it with binpick build-db")
    for key, meaning in {**HEADER_KEYS, CHECKSUM_KEY: "the checksum"}.items():
        if key not in header:
            raise DatabaseError(f"{path}: the database header lacks {key!r} ({meaning}); rebuild it")
    symmetry = header["symmetry"]
    if not (isinstance(symmetry, dict) and "axis" in symmetry and "order" in symmetry):
        raise DatabaseError(f"{path}: the database header's 'symmetry' lacks its 'axis' or 'order'; rebuild it")
    shape = header["template_shape"]
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(s, int) and s > 0 for s in shape)):
        raise DatabaseError(f"{path}: the database header's 'template_shape' is not two pixel counts; rebuild it")
    return header


def tree_sha256(tree: ViewTree) -> str:
    """SHA-256 over the view tree's arrays."""
    digest = hashlib.sha256()
    for name, array in zip(TREE_ARRAYS, (tree.parent, tree.medoid)):
        array = np.ascontiguousarray(array, dtype=np.int32)
        digest.update(f"{name}:{array.shape}".encode())
        digest.update(memoryview(array.reshape(-1).view(np.uint8)))
    return digest.hexdigest()


def read_tree(path: Path, entry, arrays: list) -> ViewTree | None:
    """The stored view tree, checked against its checksum in the header; None for a file without one."""
    if entry is None and all(array is None for array in arrays):
        return None
    if entry is None or any(array is None for array in arrays) or not isinstance(entry, dict):
        raise DatabaseError(f"{path}: the view tree is incomplete (arrays {', '.join(TREE_ARRAYS)} and the header's "
                            f"{TREE_KEY!r} go together); rebuild it")
    tree = ViewTree(*(np.asarray(array, dtype=np.int32) for array in arrays))
    if tree_sha256(tree) != entry.get("sha256"):
        raise DatabaseError(f"{path}: the view tree does not match its checksum (the file was changed after it "
                            "was written); rebuild it")
    return tree


def database_sha256(header: dict, arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the header (its JSON with sorted keys, without the checksum) and every array."""
    digest = hashlib.sha256()
    content = {key: value for key, value in header.items() if key != CHECKSUM_KEY}
    digest.update(json.dumps(content, sort_keys=True).encode())
    for name in ARRAYS:
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
        data = array.reshape(-1).view(np.uint8)
        for first in range(0, len(data), HASH_CHUNK_BYTES):
            digest.update(memoryview(data[first:first + HASH_CHUNK_BYTES]))
            release_pages(arrays[name])   # a mapped file's pages, read once, are not kept
    return digest.hexdigest()


def release_pages(array: np.ndarray) -> None:
    """Give the pages of a memory-mapped array back to the system (they are read again when needed)."""
    mapping = getattr(array, "_mmap", None)
    if mapping is not None and hasattr(mapping, "madvise"):
        mapping.madvise(mmap.MADV_DONTNEED)


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    with archive.open(info) as handle:
        return np.lib.format.read_array(handle, allow_pickle=False)


def _open_member(path: Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo, mapped: bool) -> np.ndarray:
    """A member of the archive: memory-mapped where asked and stored uncompressed, read otherwise."""
    if not mapped or info.compress_type != zipfile.ZIP_STORED:
        return _read_member(archive, info)
    with path.open("rb") as handle:
        handle.seek(info.header_offset)
        local = handle.read(ZIP_LOCAL_HEADER_BYTES)
        if len(local) != ZIP_LOCAL_HEADER_BYTES or local[:4] != ZIP_LOCAL_SIGNATURE:
            raise DatabaseError(f"{path}: the member {info.filename!r} has no zip header where the index says")
        name_length = int.from_bytes(local[26:28], "little")
        extra_length = int.from_bytes(local[28:30], "little")
        handle.seek(info.header_offset + ZIP_LOCAL_HEADER_BYTES + name_length + extra_length)
        version = np.lib.format.read_magic(handle)
        read_array_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                             else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_array_header(handle)
        offset = handle.tell()
    if dtype.hasobject:
        raise DatabaseError(f"{path}: the member {info.filename!r} holds Python objects")
    count = math.prod(shape)
    if offset + count * dtype.itemsize > path.stat().st_size:
        raise DatabaseError(f"{path}: the member {info.filename!r} runs past the end of the file (truncated)")
    if count == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")
