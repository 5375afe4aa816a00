"""The pose reference database: a part's mesh rendered as depth templates over a set of orientations."""

from .build import DatabaseConfig, build_database
from .mesh import MeshError, load_mesh, load_part
from .render import TemplateGrid, render_templates
from .sampling import detect_symmetry, grid_rotations, so3_rotations
from .store import DatabaseError, TemplateDatabase

__all__ = ["DatabaseConfig", "DatabaseError", "MeshError", "TemplateDatabase", "TemplateGrid",
           "build_database", "detect_symmetry", "grid_rotations", "load_mesh", "load_part", "render_templates",
           "so3_rotations"]
