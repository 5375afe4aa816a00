"""Registration: the topmost part's 6-DoF pose, by NCC against the database and ICP refinement.

    from registration import locate
    picks = locate(scan, database)      # list of PoseEstimate, best pick first

One thread per scan (issue 11): `pin_threads()` once, or ``with pinned_threads(): ...``
around the calls (`registration.threads`), as ``binpick locate`` and ``binpick serve`` do.
"""

from .locate import LocateConfig, LocateResult, Locator, locate
from .pose import PoseEstimate
from .threads import pin_threads, pinned_threads

__all__ = ["LocateConfig", "LocateResult", "Locator", "PoseEstimate", "locate", "pin_threads", "pinned_threads"]
