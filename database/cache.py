"""A cache of built databases, keyed by everything that makes them: mesh, calibration and settings."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path

from scanner.calibration import Calibration

from .build import DatabaseConfig, build_database
from .mesh import mesh_sha256
from .store import DatabaseError, TemplateDatabase

log = logging.getLogger(__name__)


def cache_dir() -> Path:
    """``$BINPICK_CACHE``, else ``$XDG_CACHE_HOME/binpick``, else ``~/.cache/binpick``."""
    if os.environ.get("BINPICK_CACHE"):
        return Path(os.environ["BINPICK_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "binpick"


def cache_key(mesh, calibration: Calibration, config: DatabaseConfig) -> str:
    settings = json.dumps({"mesh": mesh_sha256(mesh), "calibration": calibration.to_dict(),
                           "config": asdict(config)}, sort_keys=True, default=str)
    return hashlib.sha256(settings.encode()).hexdigest()[:16]


def cached_database(mesh, calibration: Calibration, config: DatabaseConfig, part_name: str = "part",
                    folder: str | Path | None = None, progress=None) -> tuple[TemplateDatabase, bool]:
    """The database for these inputs from the cache, built and stored there if it is not.

    Returns
    -------
    database : TemplateDatabase
    reused : bool
        Whether it came from the cache.
    """
    folder = Path(folder) if folder is not None else cache_dir()
    path = folder / f"{part_name}-{cache_key(mesh, calibration, config)}.npz"
    if path.exists():
        try:
            return TemplateDatabase.load(path), True
        except DatabaseError as exc:  # stale or damaged: build it again
            log.warning("rebuilding the cached database: %s", exc)
    database = build_database(mesh, calibration, config, part_name=part_name, progress=progress)
    database.save(path)
    return database, False
