"""Registration: the topmost part's 6-DoF pose, by NCC against the database and ICP refinement.

    from registration import locate
    picks = locate(scan, database)      # list of PoseEstimate, best pick first
"""

from .locate import LocateConfig, LocateResult, Locator, locate
from .pose import PoseEstimate

__all__ = ["LocateConfig", "LocateResult", "Locator", "PoseEstimate", "locate"]
