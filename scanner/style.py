"""One look for every picture binpick draws: `show`, `show-db`, the overlays, the notebook, the 3-D view.

A person should see at one look which part was picked and how sure binpick is:

- heights in a perceptual colour map, its colour bar beside the scene, never on it;
- missing data in a quiet light grey with a fine hatch (no colour of the height map is grey);
- the refined pose's outline bold and white with a dark halo, the rough pose's thin and dashed;
- the pick point as a target mark, the approach as an arrow (or, straight down into the page, ⊗);
- the confidence in a tag beside the pick, coloured by how sure (sure, unsure, doubtful);
- the legend below the scene; the title the scan's file name, not its path.

Everything here is data (colours, widths, sizes); `scanner.show` draws with it.
"""

from __future__ import annotations

from dataclasses import dataclass

HEIGHT_COLORMAP = "viridis"
"""Heights, in every picture (matplotlib's name; plotly's is the same, capitalised)."""

MISSING_FACE = (0.86, 0.86, 0.86)
"""Light grey under missing data: quieter than any colour of the height map, and not in it."""
MISSING_HATCH = "////"
MISSING_HATCH_COLOR = (0.66, 0.66, 0.66)
MISSING_HATCH_WIDTH = 0.6

FIGURE_WIDTH_IN = 7.5
"""Width of a scan picture; its height follows the scan's aspect (plus room for title and legend)."""
FIGURE_DPI = 110
FONT_SIZE = 8.0
TITLE_SIZE = 9.5
LEGEND_COLUMNS = 3


@dataclass(frozen=True)
class LineStyle:
    """How an outline is drawn.

    Attributes
    ----------
    color : str
        Any matplotlib colour.
    width : float
        Line width in points.
    dash : str
        Matplotlib line style: "solid", "dashed", "dotted", "dashdot".
    halo : float
        Width in points of a dark stroke under the line (0 for none), which keeps a light line
        legible on the light end of the colour map.
    """

    color: str = "white"
    width: float = 1.0
    dash: str = "solid"
    halo: float = 0.0


HALO_COLOR = "black"

# What `locate` found (overlays, notebook): the refined pose is the answer, drawn boldest.
REFINED = LineStyle("white", 2.6, "solid", 4.6)
REFINED_OTHER = LineStyle("white", 1.4, "solid", 2.8)  # picks after the best
ROUGH = LineStyle("#ff5fd2", 1.1, "dashed", 0.0)  # pink: not in viridis, and thin
CANDIDATE = LineStyle("#ff3b30", 0.9, "dotted", 0.0)
REJECTED = LineStyle("0.55", 0.9, "dashed", 0.0)
TRUTH = LineStyle("#ff3b30", 1.3, "dashed", 0.0)

# Ground truth (`binpick show`): the topmost part, parts nothing lies on, covered parts.
TRUTH_TOPMOST = LineStyle("#ff3b30", 2.0, "solid", 3.4)
TRUTH_FREE = LineStyle("white", 1.3, "solid", 2.4)
TRUTH_COVERED = LineStyle("0.6", 1.0, "dashed", 0.0)

# The pick point: a target mark; the approach: an arrow toward it.
PICK_MARKER_SIZE = 11.0
PICK_FACE = "white"
PICK_EDGE = "black"
APPROACH_COLOR = "white"
APPROACH_WIDTH = 2.2
APPROACH_LENGTH_MM = 14.0
"""Length in the picture of an approach arrow that lies in the scan plane; a tilted approach is shorter."""
APPROACH_VERTICAL_DEG = 5.0
"""An approach within this of straight down is drawn as ⊗ (into the page), not as an arrow."""


@dataclass(frozen=True)
class ConfidenceLevel:
    """A band of confidence, its word and its colour."""

    lowest: float
    word: str
    color: str


CONFIDENCE_LEVELS = (
    ConfidenceLevel(0.8, "sure", "#1a9850"),       # `binpick evaluate --confident` default
    ConfidenceLevel(0.5, "unsure", "#f59e0b"),
    ConfidenceLevel(0.0, "doubtful", "#d73027"),
)


def confidence_level(confidence: float) -> ConfidenceLevel:
    """The band a confidence (0..1) falls in."""
    for level in CONFIDENCE_LEVELS:
        if confidence >= level.lowest:
            return level
    return CONFIDENCE_LEVELS[-1]


# Charts (the notebook, the reports): the same roles on white, the refined bold and dark, the rough pink.
CHART_REFINED = "#222222"
CHART_ROUGH = ROUGH.color
CHART_BAR = "#1a9850"  # a target or bar to meet: the colour of "sure"

# The 3-D view (`binpick view`): the same roles in plotly's terms.
VIEW_REFINED_COLOR = "#f2f2f2"
VIEW_REFINED_OPACITY = 1.0
VIEW_ROUGH_COLOR = ROUGH.color
VIEW_ROUGH_OPACITY = 0.25
VIEW_GRASP_COLOR = "#00b4ff"
VIEW_POINT_SIZE = 2.0

__all__ = [name for name in dir() if name.isupper()] + ["LineStyle", "ConfidenceLevel", "confidence_level"]
