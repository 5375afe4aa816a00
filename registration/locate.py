"""The main job: from a range image to ranked, refined 6-DoF poses of parts to pick.

    scan ──spikes──▶ true top ──segment──▶ topmost part ──NCC──▶ rough poses ──ICP──▶ refined poses
                                                                          └──depth check──▶ picks

`Locator` holds what a database needs precomputed (flattened templates, model
surface points, a raycaster of the mesh); `locate` is the one-call form. Every
threshold derives from the part and the calibration in `LocateConfig.for_database`.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
from scanner import compiled

from database.store import TemplateDatabase
from scanner.pile import Bin
from scanner.scan import Scan, ScanError, organized_points, pixel_coordinates
from scanner.shadows import Camera, estimate_camera
from scanner.spikes import SpikeConfig, continuous_components, remove_spikes, spikes_at_top

from .metrics import mssd, rotation_distances_deg, rotation_error_deg
from .pose import PoseEstimate
from .refine import (ModelSurface, RefineConfig, Refinement, align_outline, best_spin, refine_pose, shown_directions,
                     slide_in_plane, slide_to_agree)
from .rough import Hypothesis, RoughConfig, TemplateIndex, coarse_ranking, rough_poses
from .rim import RimConfig, above_the_floor_inside, frame_in_layers, rim_exclusion
from .segment import Candidate, SegmentConfig, oversized_tops, segment_topmost, wide_surfaces
from .verify import PosedModel, Verdict, VerifyConfig, compare_poses, edge_heights, verify_pose


# ICP needs a few correspondences more than the six degrees of freedom it solves for.
MIN_SOURCE_POINTS = 6
# A turnover within this of a symmetry is that symmetry...
TURNOVER_SAME_DEG = 1.0
# ...and a half turn about an axis of the bounding box within this of a turnover about a principal axis is that
# turnover: ICP turns either into the other (a plate's principal axes lie 3 degrees off its edges).
TURNOVERS_DISTINCT_DEG = 10.0
# Vertices the ambiguity check measures a pose's difference at, at most.
MAX_CHECK_POINTS = 500
# Angles between templates this close to `RoughConfig.distinct_deg` are ties, decided by `rotation_error_deg`
# (`Locator.rotation_distance`); the fast angles are within 1e-9 deg of it there.
ANGLE_TIE_DEG = 1e-6


@dataclass(frozen=True)
class LocateConfig:
    """Everything `locate` needs to know, one typed object per stage.

    Build it with `LocateConfig.for_database` (thresholds from the part and the
    calibration) and change what you need with `dataclasses.replace`.

    Attributes
    ----------
    spikes, segment, rim, rough, refine, verify
        The stages' settings.
    max_candidates : int
        Parts examined per scan, from the top down...
    doubt_candidates : int
        ...and this many more where no pick so far is sure of being free: every pick is
        doubtful (`Locator.doubtful`), or there is none. A free part further down is the
        safer pick (development bracket pile-0002 of seeds 1100000: the six highest parts
        held no free one, the pick was a bracket 2 % covered; the seventh was free, and
        picked at 1.00), and better than none (development plate crowded-0006 of seeds
        1300000: three of six candidates went to one peak, each segment another covered
        plate's; the seventh was the free plate, picked at 1.00). Each costs a candidate's
        search: in four of the ten crowded bracket scans of 1100000, four more cost
        0.5-6.5 s and changed no pick.
    retry_refine_count : int
        A candidate's next grouping (`Candidate.groupings`), tried because the one before
        failed, has this many templates re-scored at full resolution
        (`RoughConfig.refine_count` for the first): a U-channel open side up ranks its
        true views some 20-50th at the coarse level, behind views of a flat side that fit
        its web alone. A pose found so is a pick only where the scan agrees with it surely
        (`Locator.search`).
    piece_top_k : int
        ...and where the grouping is a piece (`Candidate.pieces`: one face of a part, often),
        this many of their distinct best are refined (`RoughConfig.top_k` elsewhere). Many
        views fit one face, each over part of it: a bracket's long leg, tilted, its short leg
        standing nearly on edge beside it, fits best the views that leave the short leg out
        (hidden under the long one), and the views nearest the truth score worse for the
        standing leg a few degrees off (development bracket crowded-0003 of seeds 1800000:
        the six distinct best of the 64, 96-177 deg off, all refused; the nearest to the
        truth came tenth and, refined, landed 0.6 mm from it at 0.98: the only free bracket).
        Each costs a refinement of a search that failed so far.
    slide_min_confidence : float
        A pose slid within the directions ICP could not observe (`Locator.slid`) is refined
        again only where the scan agrees with it slid this much: of 162 slid poses of the
        development speed scans (bracket, plate, channel) that agreed less, none was taken
        after refining; the five taken agreed 0.74-1.0 slid, and refining again is most of a
        slide's cost.
    climb_min_violated : float
        An accepted pose not sure that the scan sees through over more than this share of its
        judged pixels is moved along the directions ICP observed least to where the depth check
        agrees with it most (`Locator.climbed`): a pose left off along a free direction shows it
        as a strip seen through at one end (2-3 % on the case that asked for it, left 2 mm off;
        the right poses a search without this bound moved by noise, on development channels,
        were seen through 1.1 % at most).
    climb_min_gain : float
        ...and moved only where the scan agrees with it more by this (ten pixels of a footprint
        of 2 000).
    explanation_tie : float
        Refined poses of one grouping whose `explanation_score` lies within this of the
        highest explain it alike: of those, the one the scan agrees with most wins
        (`Locator.best_refined`).
    max_picks : int
        Picks returned at most. A pick something may lie on (see `Locator.doubtful`)
        does not end the search: a free part further down comes first if there is one.
    min_doubtful_explanation : float
        A doubtful pick whose `explanation_score` is below this (it leaves most of the
        pixels segmented for it unexplained) is no pick (`Locator.explains_little`)...
    min_unexplaining_confidence : float
        ...nor is a pick that does not explain its segment (`Locator.explains`) and that the
        scan agrees with less than this (`Locator.too_unsure`).
    roi_mm : (x0, y0, x1, y1) or None
        Region of interest in the scanner frame; pixels outside (a bin's rim, the
        conveyor) are never parts.
    camera : Camera or None
        The scanner's triangulation angle and camera side; None reads them off each
        scan's shadows (`scanner.shadows.estimate_camera`).
    bin : Bin or None
        The bin, in the scanner frame (`scanner.pile.Bin`, ``--bin``): its walls and rim
        are never a part. None: a rim is estimated from the scan.
    source_depth_mm : float
        Scan pixels farther than this from the rough model's surface are not given to ICP.
    source_margin_px : int
        ...nor pixels farther than this outside its footprint.
    floor_clearance_mm : float
        The search ends where the top of what is left lies within this of the floor: no
        part lies so low, and what is left is the floor (development bracket crowded-0008
        of seeds 1100000: four candidates cut out of the floor, 3 s, none a part). Nor is
        what lies this near the floor handed on with the top where neither of the thesis's
        algorithms makes a part of it (`floor_top`).
    floor_percentile : float
        Without a bin, the floor is this percentile of the scan's heights: its lowest
        surface, above the few spikes below it that spike removal leaves.
    check_ambiguity : bool
        Whether a pick turned over about the part's own axes is tried too (`Locator.turn_over`),
        for a part not sampled as round (a part round about an axis shows its two ends
        apart from any side: a bolt's head, a bushing's flange).
    decisive_mm2 : float
        ...and the scan tells a turnover from the pick where it gives one of them this much
        area more (`verify.compare_poses`: agreeing less seen through, where the two differ)...
    decisive_share : float
        ...and this share of the pixels where they differ, at least. On development seeds
        (140000), where the scan showed the difference between a pick and its turnover it
        gave one of them 14-72 mm2 more, 50-100 % of the pixels where they differ, and the
        right one; where it could not (a channel on its side, a plate on its edge), 0-2 mm2.
    ambiguity_mm : float
        A turnover the scan does not tell from the pick makes it ambiguous where some vertex
        lies farther than this from where the pick puts it.
    turnover_min_confidence : float
        A turnover the scan agrees with less than this before ICP (its depth check's
        confidence, seated on the scan) is not refined: ICP moves a pose a few millimetres
        and degrees at most, and the scan refutes the rest of it. Of 1 258 turnovers
        refined on development seeds 1400000, none the scan agreed with less than 0.74
        (bracket), 0.88 (channel) or 0.32 (plate: upside down it keeps its outline) was
        accepted once refined; 350 of the bracket's 720 lay below 0.2, each a refinement
        (20-25 ms) for nothing.
    max_ranked_cover : float
        Of two doubtful picks, one seen covered and overhung together over more than this
        comes after an ambiguous one (`Locator.rank`): of the 1 303 picks of 880 development
        scans (bracket, channel, plate of seeds 2200000-2500000) 12 of the 41 seen so over
        2.5 % were right, 14 of the 22 from 2.0 to 2.5 %, and 70 of the 182 ambiguous (38 %).
        An ambiguous pick seen so is no pick at all (`Locator.covered_and_ambiguous`).
    shadow_weight : float
        Of two doubtful picks, the one less covered (and overhung) comes first, a shadowed pixel counting
        for this much of a covered one (`Locator.rank`): a free bolt 4.5 % shadowed by the
        wall must come after one 1.9 % covered (development seeds 50000: below 0.42); a
        channel 21 % shadowed and 0.3 % covered, 30 % covered in truth, after a free one
        1.8 % shadowed and 1.2 % covered (development standing-0003 of seeds 1200000: above
        0.05).
    min_ranked_explanation : float
        ...and before that, one whose `explanation_score` is at least this comes before one
        whose is not (`Locator.rank`).
    gripper : registration.grasp.Gripper or None
        With a gripper, a part is a pick only where it can grip it (`registration.grasp`).
    pick_points : tuple of registration.grasp.PickPoint or None
        Where to grip the part, in the model frame; None: derived from the mesh.
    grasp : registration.grasp.GraspConfig or None
        The grasp check's settings; None: its defaults.
    """

    spikes: SpikeConfig
    segment: SegmentConfig
    rim: RimConfig
    rough: RoughConfig
    refine: RefineConfig
    verify: VerifyConfig
    max_candidates: int = 6
    doubt_candidates: int = 2
    retry_refine_count: int = 64
    piece_top_k: int = 12
    slide_min_confidence: float = 0.5
    climb_min_violated: float = 0.015
    climb_min_gain: float = 0.005
    explanation_tie: float = 0.01
    max_picks: int = 1
    min_doubtful_explanation: float = 0.25
    min_unexplaining_confidence: float = 0.9
    roi_mm: tuple[float, float, float, float] | None = None
    camera: Camera | None = None
    bin: Bin | None = None
    source_depth_mm: float = 2.0
    source_margin_px: int = 2
    floor_clearance_mm: float = 0.5
    floor_percentile: float = 0.5
    check_ambiguity: bool = True
    decisive_mm2: float = 2.5
    decisive_share: float = 0.5
    ambiguity_mm: float = 1.0
    turnover_min_confidence: float = 0.2
    max_ranked_cover: float = 0.025
    shadow_weight: float = 0.2
    min_ranked_explanation: float = 0.5
    gripper: "Gripper | None" = None
    pick_points: "tuple[PickPoint, ...] | None" = None
    grasp: "GraspConfig | None" = None

    @classmethod
    def for_database(cls, database: TemplateDatabase, **overrides) -> "LocateConfig":
        """Defaults derived from the database's part (diameter, template areas) and calibration (pitch)."""
        calibration = database.calibration
        pitch = max(calibration.x_pitch_mm, calibration.y_pitch_mm)
        diameter = database.part_diameter_mm
        step = float(database.header.get("sampling", {}).get("step_deg", 5.0))
        config = cls(
            spikes=SpikeConfig(),
            segment=SegmentConfig.for_part(diameter, database.template_areas, calibration,
                                           thickness_mm=thinnest_extent_mm(database.mesh)),
            rim=RimConfig.for_part(diameter, calibration),
            rough=RoughConfig(search_mm=diameter / 4, distinct_deg=2 * step, refine_count=16),
            refine=RefineConfig(correspondence_mm=(4 * pitch, 2 * pitch, pitch), iterations=20,
                                # the rough pose is off by up to half a grid step and a few pixels, and a polygon's
                                # turn about its axis by up to half its period (`polygon_turn_deg`)
                                max_shift_mm=8 * pitch,
                                max_turn_deg=max(3 * step, polygon_turn_deg(database.symmetry) / 2)),
            verify=VerifyConfig(agree_mm=pitch, differ_mm=4 * pitch),
            source_depth_mm=4 * pitch,
            # a part's top lies at least its thinnest extent above the floor; the floor's own top (its 101st highest
            # pixel) a few noise sigmas, well within the scan's agreement with a model
            floor_clearance_mm=min(thinnest_extent_mm(database.mesh) / 2, 2 * pitch),
        )
        return replace(config, **overrides)


@dataclass(frozen=True)
class Search:
    """One grouping of a candidate searched (`Locator.search`): what a user reads to see why a scan got its picks.

    Attributes
    ----------
    candidate : int
        Index of the candidate in `LocateResult.candidates`.
    grouping : str
        Which of its groupings (`Candidate.name_of`).
    pixels : int
        Its size.
    estimate : PoseEstimate or None
        The best pose found from it (None: no hypothesis had points to refine).
    accepted : bool
        Whether the depth check accepted that pose.
    score : float
        Its `explanation_score`.
    """

    candidate: int
    grouping: str
    pixels: int
    estimate: PoseEstimate | None
    accepted: bool
    score: float


@dataclass
class LocateResult:
    """Picks of one scan, with what it took.

    Attributes
    ----------
    picks : list of PoseEstimate
        Best pick first; empty if nothing is pickable.
    timing_ms : dict
        Milliseconds spent in "segment", "ncc", "icp" (refinement and depth check) and "total".
    candidates : list of Candidate
        Every part segmented, picked or not.
    rejected : list of PoseEstimate
        Best hypotheses of candidates that failed the depth check.
    camera : Camera or None
        The triangulation geometry used for the depth check.
    searches : list of Search
        Every grouping searched, in order, with what its search found.
    """

    picks: list[PoseEstimate] = field(default_factory=list)
    timing_ms: dict = field(default_factory=dict)
    candidates: list[Candidate] = field(default_factory=list)
    rejected: list[PoseEstimate] = field(default_factory=list)
    camera: Camera | None = None
    searches: list[Search] = field(default_factory=list)


@dataclass
class ScanState:
    """One scan on its way through the pipeline.

    Attributes
    ----------
    heights : (H, W) ndarray
        Heights with spikes and small blobs removed.
    calibration : Calibration
    source : str
    camera : Camera or None
    exclude : (H, W) bool ndarray
        Pixels no part is looked for in: outside the region of interest, oversized
        tops (rim, floor), and parts already dealt with.
    floor_mm : float or None
        What parts lie on: the bin's floor if a bin is given, else the scan's lowest surface.
    rim_sought : bool
        Whether the bin's rim is known (given, or found above the parts) or was looked for
        below the top already (`Locator.look_for_rim`).
    beyond : (H, W) bool ndarray or None
        Pixels no part is segmented in, though templates are still compared with them: a
        rim found below the top of the parts (`Locator.look_for_rim`).
    patches : (labels, n) or None
        The surface patches of `heights` (`scanner.spikes.continuous_components`), by which
        spikes are told at each part's top (`Locator.remove_spikes_at_top`); made when first
        needed.
    """

    heights: np.ndarray
    calibration: object
    source: str
    camera: Camera | None
    exclude: np.ndarray
    floor_mm: float | None = None
    rim_sought: bool = False
    beyond: np.ndarray | None = None
    patches: tuple[np.ndarray, int] | None = None

    def unsegmented(self) -> np.ndarray:
        """(H, W) bool: the pixels no part is segmented in (`exclude`, and `beyond` if any)."""
        return self.exclude if self.beyond is None else self.exclude | self.beyond

    def searchable(self) -> np.ndarray:
        """(H, W) bool: the pixels a template may be compared with (valid, not excluded)."""
        return np.isfinite(self.heights) & ~self.exclude

    def set_aside(self, mask: np.ndarray, margin_px: int) -> None:
        """Leave `mask` (and `margin_px` around it) out of the search for further parts."""
        self.exclude |= compiled.dilate(mask, margin_px)


def turnovers(mesh, symmetry) -> np.ndarray | None:
    """Half turns about the part's own axes that are not among its symmetries, (n, 3, 3).

    The axes are the principal axes of inertia and those of the part's oriented bounding
    box that are not within `TURNOVERS_DISTINCT_DEG` of them: for a box-like part they
    are the same; for an angle bracket the principal axes lie
    24 degrees off its legs, and only a half turn about a leg's own axes turns the bracket
    over onto the outline it showed (its hidden leg moved to the other edge of the leg seen).
    None where there is none: for a part round about an axis with a flip (a washer, a
    dowel pin) every half turn is a symmetry or a turn about the axis.
    """
    from scipy.spatial.transform import Rotation

    def half_turns(axes: np.ndarray) -> np.ndarray:
        return Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()

    found = [turn for turn in half_turns(np.asarray(mesh.principal_inertia_vectors, dtype=float))
             if rotation_error_deg(turn, np.eye(3), symmetry) > TURNOVER_SAME_DEG]
    box_axes = np.asarray(mesh.bounding_box_oriented.primitive.transform, dtype=float)[:3, :3].T
    for turn in half_turns(box_axes):
        if rotation_error_deg(turn, np.eye(3), symmetry) > TURNOVER_SAME_DEG and \
                all(rotation_error_deg(turn, other, symmetry) > TURNOVERS_DISTINCT_DEG for other in found):
            found.append(turn)
    return np.array(found) if found else None


def turned_about(pose: np.ndarray, turn: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """`pose` turned by `turn` (a rotation in the model frame) about the model point `centre`."""
    turned = pose.copy()
    turned[:3, :3] = pose[:3, :3] @ turn
    turned[:3, 3] = pose[:3, 3] + pose[:3, :3] @ (centre - turn @ centre)
    return turned


def thinnest_extent_mm(mesh) -> float:
    """The smallest side of the part's oriented bounding box: how far it stands up from what it lies on, at least."""
    return float(np.min(mesh.bounding_box_oriented.primitive.extents))


def explanation_score(verdict, grouping: np.ndarray) -> float:
    """How well a posed model explains the scan: agreement less contradictions, the scan below the model and
    the pixels of the segmented part (`grouping`) it leaves unexplained (a bracket flipped end for end puts its
    hole where the scan shows its plate)."""
    return agreement(verdict) - unexplained_share(grouping, verdict)


def agreement(verdict) -> float:
    """How well the scan agrees with a posed model on its own footprint: its confidence less the share it
    contradicts (seen through it, or below where it rests)."""
    return verdict.confidence - verdict.violated


def unexplained_share(grouping: np.ndarray, verdict) -> float:
    """Fraction of the segmented pixels `grouping` where the posed model does not agree with the scan."""
    total = int(grouping.sum())
    if total == 0 or verdict.agree is None:
        return 0.0
    return 1.0 - float((grouping & verdict.agree).sum()) / total


class Locator:
    """The registration pipeline for one database.

    Parameters
    ----------
    database : TemplateDatabase
    config : LocateConfig, optional
        Default: `LocateConfig.for_database(database)`.
    """

    def __init__(self, database: TemplateDatabase, config: LocateConfig | None = None):
        self.database = database
        self.config = config or LocateConfig.for_database(database)
        self.index = TemplateIndex.build(database, self.config.rough)
        mesh = database.mesh
        pitch = min(database.calibration.x_pitch_mm, database.calibration.y_pitch_mm)
        self.surface = ModelSurface(mesh, spacing_mm=pitch)
        self.model = PosedModel(mesh)
        self.symmetry = database.symmetry
        self.spin_period_deg = skipped_turn_deg(database.symmetry, database.mesh_symmetry)
        # a part sampled as round shows its ends apart from any side (a bolt's head, a bushing's flange)
        self.turnovers = turnovers(mesh, database.mesh_symmetry) \
            if self.config.check_ambiguity and not database.symmetry.continuous else None
        self.middle = np.asarray(mesh.bounds, float).mean(axis=0)
        self.check_points = np.asarray(mesh.vertices, float)[:: max(1, len(mesh.vertices) // MAX_CHECK_POINTS)]
        # a flat face up leaves the turn about the vertical to its outline, within a whole sampling step: NCC tells
        # a flat face's neighbouring turns apart poorly, and its rough pose may be the neighbouring template's
        # (development channel standing-0002 of seeds 180000: 8.2 deg off at a 7.5 deg step). Not for a part
        # sampled as round: its turn about its axis is `best_spin`'s
        step = float(database.header.get("sampling", {}).get("step_deg", 5.0))
        self.outline_turn_deg = 0.0 if database.symmetry.continuous else step

    def locate(self, scan: Scan) -> LocateResult:
        """Find the parts to pick in `scan`, best first (see the module's description)."""
        timer = StageTimer()
        result = LocateResult()
        with timer("segment"):
            state = self.prepare(scan)
        result.camera = state.camera
        while len(result.candidates) < self.candidate_budget(result):
            with timer("segment"):
                if result.candidates:  # (`prepare` removed those above the scan's top)
                    self.remove_spikes_at_top(state)
                candidate = segment_topmost(state.heights, state.calibration, self.config.segment,
                                            state.unsegmented(), self.config.spikes.max_spike_px,
                                            centred={c.peak for c in result.candidates}, floor_mm=self.floor_top(state))
            if candidate is None or self.on_the_floor(state, candidate):
                break
            result.candidates.append(candidate)
            estimate, accepted, score = None, False, -np.inf
            spared = np.zeros(candidate.mask.shape, bool)   # pieces the scan accepts a pose of, though not surely
            for retry, grouping in enumerate(candidate.groupings):  # the next grouping only if the one before fails
                if accepted:
                    break
                guessed = candidate.guessed(grouping)
                found, found_accepted, found_score = self.search(state, candidate, grouping, timer, wider=bool(retry),
                                                                 sure=guessed,
                                                                 or_explained=grouping is candidate.regrouped)
                result.searches.append(Search(len(result.candidates) - 1, candidate.name_of(grouping),
                                              int(grouping.sum()), found, found_accepted, found_score))
                with timer("icp"):
                    if self.spares(state, candidate, grouping, found, found_accepted):
                        spared |= grouping
                # a pose refused stands for the candidate (its footprint set aside) as algorithm 2 had it, a guessed
                # grouping's only where nothing else does
                if found is not None and (found_accepted or estimate is None
                                          or (not guessed and found.confidence > estimate.confidence)):
                    estimate, accepted, score = found, found_accepted, found_score
                    explained = candidate.judged(grouping)
            if not accepted and estimate is not None and self.turnovers is not None \
                    and estimate.confidence >= self.config.verify.min_confidence:
                with timer("icp"):
                    turned = self.turned_instead(state, estimate, explained)
                if turned is not None:
                    estimate, accepted, score = turned
            if accepted and self.turnovers is not None:
                with timer("icp"):
                    estimate = self.turn_over(state, estimate, explained, score)
            # -- the grasp (issue 12): a part the gripper cannot reach is no pick, and the next part is tried
            if accepted and self.config.gripper is not None:
                from .grasp import attach_grasp
                with timer("grasp"):
                    accepted = attach_grasp(estimate, state.heights,
                                            self.model.heights(estimate.pose, state.calibration),
                                            state.calibration, self.config, self.database)
            # -- end of the grasp
            if not accepted:
                with timer("segment"):
                    self.look_for_rim(state)
            if estimate is not None:
                (result.picks if accepted and not self.refused(estimate) else result.rejected).append(estimate)
            aside = self.searched(candidate, estimate, accepted, score)
            state.set_aside(aside if accepted else aside & ~spared, self.config.source_margin_px)
            if sum(not self.doubtful(p) for p in result.picks) >= self.config.max_picks:
                break
        # top down as found, but a pick that may lie under something comes after those that do not
        result.picks.sort(key=self.rank)
        del result.picks[self.config.max_picks:]
        result.timing_ms = timer.totals()
        return result

    # -- the stages ------------------------------------------------------------------
    def prepare(self, scan: Scan) -> ScanState:
        """Check the scan against the database, remove spikes, read the camera off the shadows, set the rim aside
        (and the tops wider than a part's, but inside the bin above its floor: `rim.above_the_floor_inside`)."""
        self.database.check_calibration(scan.calibration, scan.source)
        if not scan.valid.any():
            raise ScanError(f"{scan.source}: the scan has no valid pixels")
        calibration, spikes = scan.calibration, self.config.spikes
        heights = remove_spikes(scan.heights, calibration.z_scale_mm, spikes).heights
        aside = oversized_tops(heights, calibration, self.config.segment, spikes.max_spike_px,
                               calibration.z_scale_mm)
        floor = self.floor(heights)
        rim, box = rim_exclusion(heights, aside, calibration, self.config.rim, floor, self.config.bin)
        if box is not None:   # what is wide inside the bin, above its floor, is parts touching at one height
            aside &= ~above_the_floor_inside(heights, rim, floor, self.config.floor_clearance_mm)
        exclude = self.region_outside(scan) | aside | rim
        rest = np.where(exclude, np.nan, heights)
        if exclude.any() and np.isfinite(rest).sum() > spikes.max_spike_px:
            # a rim above the parts held the virtual plane up: look for the spikes below it too
            below = remove_spikes(rest, calibration.z_scale_mm, spikes)
            heights = np.where(below.spikes | below.blobs, np.nan, heights)
        camera = self.config.camera or estimate_camera(heights, calibration)
        return ScanState(heights, calibration, scan.source, camera, exclude, self.floor(heights), box is not None)

    def remove_spikes_at_top(self, state: ScanState) -> None:
        """Remove the spikes above the true top of what is left to segment, as `prepare` did above the scan's.

        A reflection lower than the topmost part survives the scan's spike removal; once
        the parts above it are set aside it is the top, and the thesis's test (a patch of
        at most N pixels cut off by a jump, above the virtual plane) tells it from a part
        there as it does at the scan's top (development bracket pile-0002 of seeds 1100000:
        a 33 px blob 22 mm above the floor was segmented with the whole floor around it,
        9 838 px, and searched for a second, one of the six candidates a scan looks at).
        """
        usable = np.where(state.unsegmented(), np.nan, state.heights)
        if np.isfinite(usable).sum() <= self.config.spikes.max_spike_px:
            return
        if state.patches is None:
            state.patches = continuous_components(state.heights, self.config.spikes.min_jump_mm)
        spikes, _ = spikes_at_top(usable, state.patches, self.config.spikes, state.calibration.z_scale_mm)
        if spikes.any():
            state.heights = np.where(spikes, np.nan, state.heights)

    def floor(self, heights: np.ndarray) -> float:
        """The bin's floor if given, else the scan's lowest surface (a low percentile of its heights)."""
        if self.config.bin is not None:
            return float(self.config.bin.floor_z_mm)
        return float(np.nanpercentile(heights, self.config.floor_percentile))

    def look_for_rim(self, state: ScanState) -> None:
        """Once per scan, where a part failed and no rim is known: a rim below the top of the parts heaped above
        it (`rim.frame_in_layers` over `segment.wide_surfaces`), where no part is segmented from then on.

        Found from the top down (`prepare`), a rim is set aside only where it is the top: in
        most rim scenes of the larger parts parts lay above it, and its pieces, cut apart by
        the wall's shadow, were segmented as parts (development plate rim-0007 of seeds
        140000: four of the six candidates a scan looks at, no pick). Templates are still
        compared with it (`ScanState.beyond`): left out of the masked NCC as well, it
        changed the rough pose of a bracket lying by the wall (bracket seq00-0001 of seeds
        150000: right before, no pick).
        """
        if state.rim_sought:
            return
        state.rim_sought = True
        wide = wide_surfaces(state.heights, state.calibration, self.config.segment)
        box = frame_in_layers(state.heights, wide, state.calibration, self.config.rim, state.floor_mm)
        if box is not None:
            state.beyond = box.outside(state.heights.shape, state.calibration, self.config.rim.margin_mm)

    def region_outside(self, scan: Scan) -> np.ndarray:
        """Pixels outside the region of interest."""
        outside = np.zeros(scan.shape, bool)
        if self.config.roi_mm is None:
            return outside
        x0, y0, x1, y1 = self.config.roi_mm
        x, y = pixel_coordinates(scan.shape, scan.calibration)
        return ~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))

    def search(self, state: ScanState, candidate: Candidate, grouping: np.ndarray, timer: "StageTimer",
               wider: bool = False, sure: bool = False,
               or_explained: bool = False) -> tuple[PoseEstimate | None, bool, float]:
        """Rough poses of `grouping`, refined and verified (`refine_and_verify`).

        `wider` (a grouping tried because the one before failed): where no pose is
        accepted, the search runs again over `LocateConfig.retry_refine_count` templates
        at full resolution, and a pose it finds among the templates not tried yet is
        taken only where the scan agrees with it surely (`VerifyConfig.sure_confidence`):
        searched wider, a grouping of pieces of several brackets fitted one of them
        35-64 mm off with confidence 0.80-0.94 (development seeds). `sure`: every pose
        found must be sure so (a grouping the algorithms did not make, `Candidate.guessed`).
        `or_explained`: or explain the grouping (`surely`), where the grouping is all of a
        part the scan shows, as `Candidate.regrouped` is (an algorithm's grouping and the thin
        faces its edges ate), which a pose far off does not explain: the last channel of a
        sequence, open side up, was refused at 0.961-0.967, 0.3 mm off, explaining 86 % of its
        web and walls (development channel seq00-0006 of seeds 1200000: no pick).

        A pose accepted though it explains less of the candidate than the depth check asks
        of its own footprint (`explanation_score` below `VerifyConfig.min_confidence`) is
        searched wider too, and a pose found so is taken where the scan shows it rather than
        the first (`shows_rather`): a U-channel on its back was taken for one on its side,
        the top of that side fitting its web and leaving its two walls unexplained
        (development channel seq00-0001 of seeds 180000: 24 mm off at 0.96; the right pose,
        accepted and explaining more, was among the 64 templates). A higher
        `explanation_score` alone is not enough: of two poses a few degrees apart it is
        noise (development nut sequence of seeds 170000: right poses replaced by poses
        6 deg off). Not for a part sampled as round, whose views differ only in where its
        axis points: a bolt's segment often holds a neighbour's pixels, and searching those
        wider took a third more time and changed no first pick of the bolt's 240 piles or
        of the round zoo parts' reports. Sure poses are searched so too: where only poses
        not sure were, a channel at 90 deg accepted at 1.00 was left so (development
        rim-0008 of seeds 160000). The wider search takes up the first search's hypotheses
        after a sure pose too, which the first never refined: a channel on its side, its wall
        laid on the web of one on its back and the rest sunk under it where the scan cannot
        refute it, agreed at 1.00, and the right pose, next in line, was left out of both
        (development channel crowded-0001 of seeds 1200000: 24 mm off, picked). Searching
        for a pose that explains more, only a sure pose that explains more than the one
        found ends the search: the second of two such channels on their sides came first in
        the wider search and ended it short of the right pose (development channel
        standing-0008 of seeds 1300000); ended by no sure pose, the nut's wider searches
        refined every hypothesis (its ICP time doubled).

        With the view tree's search (``rough.search="tree"``), the exhaustive search is
        run too where the tree's best pose is not one the scan agrees with surely, and
        the better of the two kept.
        """
        # one coarse ranking for both searches, as a wider one may follow (the exhaustive search's, the same whatever
        # number of templates it is cut at; the tree's descent depends on how many it is asked for)
        exhaustive = self.config.rough.search != "tree"
        with timer("ncc"):
            ranking = self.ranking(state, grouping) if exhaustive else None
            hypotheses = self.rough(state, grouping, ranking=ranking)
        tried = set()
        with timer("icp"):
            found = self.surely(self.refine_and_verify(state, candidate, hypotheses, grouping, tried), sure,
                                or_explained)
        unexplained = found[1] and not self.explains(found[2])
        if (wider and not found[1]) or unexplained:
            with timer("ncc"):
                more = [h for h in self.rough(state, grouping, wider=True, ranking=ranking,
                                              piece=candidate.is_piece(grouping)) if h.template not in tried]
            with timer("icp"):
                other = self.surely(self.refine_and_verify(state, candidate, more, grouping, explaining_more_than=(
                    found[2] if unexplained else None)), sure or not found[1], or_explained)
            if other[1] and (not found[1] or self.shows_rather(state, found[0], other[0])):
                return other
        if self.index.tree is None or (found[1] and found[0].confidence >= self.config.verify.sure_confidence):
            return found
        with timer("ncc"):
            more = [h for h in self.rough(state, grouping, exhaustive=True) if h.template not in tried]
        with timer("icp"):
            other = self.surely(self.refine_and_verify(state, candidate, more, grouping), sure, or_explained)
        if other[0] is not None and (found[0] is None or (other[1], other[2]) > (found[1], found[2])):
            return other
        return found

    def surely(self, found: tuple[PoseEstimate | None, bool, float], sure: bool,
               or_explained: bool = False) -> tuple[PoseEstimate | None, bool, float]:
        """`found` (estimate, accepted, score), accepted only where sure (`VerifyConfig.sure_confidence`) if `sure`
        (or, with `or_explained`, where it explains its grouping as the depth check asks of its own footprint: a
        score of `VerifyConfig.min_confidence`, a part sampled as round too)."""
        estimate, accepted, score = found
        if sure and accepted and estimate.confidence < self.config.verify.sure_confidence \
                and not (or_explained and score >= self.config.verify.min_confidence):
            return estimate, False, score
        return found

    def rough(self, state: ScanState, grouping: np.ndarray, exhaustive: bool = False,
              wider: bool = False, ranking=None, piece: bool = False) -> list[Hypothesis]:
        """NCC rough poses of the candidate pixels `grouping` (by the exhaustive search, or wider, if asked, of a
        piece if `piece`; from `ranking`, the coarse search's, if made already: `coarse_ranking`)."""
        return rough_poses(state.heights, state.searchable(), grouping, self.index, state.calibration,
                           self.rough_config(exhaustive, wider, piece), distance=self.rotation_distance,
                           ranking=ranking)

    def ranking(self, state: ScanState, grouping: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The exhaustive coarse search's ranking of `grouping`, long enough for the wider search too."""
        return coarse_ranking(state.heights, state.searchable(), grouping, self.index, state.calibration,
                              self.rough_config(wider=True))

    def rough_config(self, exhaustive: bool = False, wider: bool = False, piece: bool = False) -> RoughConfig:
        """The NCC search's settings: for the exhaustive search, or re-scoring `retry_refine_count` templates (and
        refining `piece_top_k` hypotheses of a piece), if asked."""
        config = replace(self.config.rough, search="exhaustive") if exhaustive else self.config.rough
        if wider:
            config = replace(config, refine_count=max(config.refine_count, self.config.retry_refine_count))
            if piece:
                config = replace(config, top_k=max(config.top_k, self.config.piece_top_k))
        return config

    def refine_and_verify(self, state: ScanState, candidate: Candidate, hypotheses: list[Hypothesis],
                          grouping: np.ndarray | None = None, tried: set | None = None,
                          explaining_more_than: float | None = None) -> tuple[PoseEstimate | None, bool, float]:
        """Refine the hypotheses and keep the one the scan agrees with best.

        Best is accepted first, then the highest `explanation_score`, within a tie (see
        `best_refined`). A pose the scan agrees with surely (`VerifyConfig.sure_confidence`) ends
        the hypotheses; given `explaining_more_than`, only one whose score is higher (the
        search for a pose that explains more than one found already, which a pose sure but
        explaining no more would end short of it). A pose not sure is slid where ICP left it
        free (`slid`), and the slid pose taken where the scan accepts it and agrees with it more; one accepted but
        seen through is moved along those directions to where the scan agrees with it most, accepted there or not
        (`climbed`).
        Returns the best estimate, whether it is accepted, and its score; the templates
        refined are added to `tried`, if given.
        """
        judged = candidate.judged(candidate.mask if grouping is None else grouping)
        refined_poses = []
        for hypothesis in hypotheses:
            refined = self.refined_from(state, hypothesis.pose)
            if refined is None:
                continue
            if tried is not None:
                tried.add(hypothesis.template)
            verdict = self.verdict(state, refined.pose)
            slid = None if verdict.accepted and verdict.confidence >= self.config.verify.sure_confidence \
                else self.slid(state, refined, verdict)
            if slid is not None:
                slid_verdict = self.verdict(state, slid.pose)
                if self.slid_better(slid_verdict, verdict):
                    refined, verdict = slid, slid_verdict
            if self.may_climb(verdict):
                climbed = self.climbed(state, refined, verdict)
                if climbed is not None:
                    refined, verdict = climbed
            estimate = PoseEstimate(refined.pose, hypothesis.pose, hypothesis.score, refined.fitness,
                                    refined.rmse_mm, verdict.confidence, hypothesis.template, verdict.covered,
                                    candidate.algorithm, refined.unobserved, verdict.shadowed, candidate.mask,
                                    verdict.footprint, overhung=verdict.overhung)
            estimate.explanation = explanation_score(verdict, judged)
            refined_poses.append((estimate, verdict.accepted))
            if verdict.accepted and verdict.confidence >= self.config.verify.sure_confidence \
                    and (explaining_more_than is None or estimate.explanation > explaining_more_than):
                break  # the scan agrees with it so well that no other hypothesis can do better
        if not refined_poses:
            return None, False, -np.inf
        best, accepted = self.best_refined(refined_poses)
        return best, accepted, best.explanation

    def best_refined(self, refined_poses: list[tuple[PoseEstimate, bool]]) -> tuple[PoseEstimate, bool]:
        """Of refined poses (estimate, accepted), in the order refined: accepted first; of those, the ones whose
        `explanation_score` lies within `explanation_tie` of the highest; of those, the one the scan agrees with
        most, then the higher score, then the least ICP residual (the first refined of equals). Where none is
        accepted, the highest score, then the least residual: the refused pose stands for the candidate (its
        footprint set aside, `searched`), and which of two refused poses does was left as it was.

        Scores a few pixels apart are noise, and the scan's agreement over the pose's own
        footprint tells them apart: a lone nut lying flat, its turn about the vertical seen
        only in its outline, was refined from five views; three landed 0.15-0.30 mm from
        it at 0.968-0.969, one turned 13 deg at 0.961 explained 0.2 % more of its segment
        (0.752 against 0.750: a pixel of 644) and was picked, 2.2 mm off (development nut
        seq04-0007 of seeds 2200000).
        """
        pool = [estimate for estimate, ok in refined_poses if ok]
        if not pool:
            return max((estimate for estimate, _ in refined_poses), key=lambda e: (e.explanation, -e.rmse_mm)), False
        highest = max(estimate.explanation for estimate in pool)
        tied = [estimate for estimate in pool if estimate.explanation >= highest - self.config.explanation_tie]
        return max(tied, key=lambda e: (e.confidence, e.explanation, -e.rmse_mm)), True

    def explains(self, score: float) -> bool:
        """Whether a pose whose `explanation_score` is `score` explains its grouping as the depth check asks of its
        own footprint (`VerifyConfig.min_confidence`); one that does not is searched wider (`search`). A part
        sampled as round always does: its segment often holds a neighbour's pixels, and its views differ only in
        where its axis points."""
        return self.symmetry.continuous or score >= self.config.verify.min_confidence

    def refine(self, state: ScanState, points: np.ndarray, rough_pose: np.ndarray):
        """ICP from the rough pose, with the turn about the axis the sampling skipped, and the outline.

        1. the turn that fits best, every two spin steps over one period (the hexagon's 60 deg);
        2. ICP (`refine_pose`);
        3. the turn again, every spin step, now that the axis is right; a wrong turn may have
           held the axis off by a degree or two, so ICP settles once more;
        4. where ICP could not observe a translation (a flat top, a bare shank), the outline
           is laid on the scan's edges (`align_outline`);
        5. for a part sampled as round, left its axis unobserved, the pose is slid along it to
           where its footprint agrees with the scan most (`slide_to_agree`).
        """
        config = self.config.refine
        start = rough_pose
        if self.spin_period_deg:
            turns = np.arange(0.0, self.spin_period_deg, 2 * config.spin_step_deg)
            start = best_spin(points, start, self.surface, self.symmetry.axis, turns, config.correspondence_mm[0])
        refined = refine_pose(points, start, self.surface, config)
        if self.spin_period_deg:
            turns = np.arange(0.0, self.spin_period_deg, config.spin_step_deg)
            turned = best_spin(points, refined.pose, self.surface, self.symmetry.axis, turns,
                               config.correspondence_mm[-1])
            settle = replace(config, correspondence_mm=config.correspondence_mm[-2:])
            refined = refine_pose(points, turned, self.surface, settle)
        if refined.unobserved:
            model_heights = self.model.heights(refined.pose, state.calibration)
            aligned = align_outline(refined.pose, refined.weak, state.heights, model_heights, state.calibration,
                                    config, self.config.segment.edge_jump_mm, self.config.verify.agree_mm,
                                    self.outline_turn_deg)
            if self.symmetry.continuous:
                if aligned is not refined.pose:   # moved: the model is raycast where it now is
                    model_heights = self.model.heights(aligned, state.calibration)
                aligned = slide_to_agree(aligned, refined.weak, state.heights, model_heights, state.calibration,
                                         config, self.config.verify.agree_mm)
            refined.pose = aligned
        return refined

    def refined_from(self, state: ScanState, pose: np.ndarray) -> Refinement | None:
        """`refine` from `pose` with the scan points near it (`source_points`); None where there are fewer than
        ICP needs (`MIN_SOURCE_POINTS`)."""
        points = self.source_points(state, pose)
        if len(points) < MIN_SOURCE_POINTS:
            return None
        return self.refine(state, points, pose)

    def slid(self, state: ScanState, refined: Refinement, verdict) -> Refinement | None:
        """A refined pose slid within the directions ICP could not observe, as far as the NCC search may have put
        it off (`RoughConfig.search_mm`), to where its footprint agrees with the scan most (`slide_in_plane`, on
        a gain of `RefineConfig.slide_min_gain`), and refined again from there; None where it does not move, or
        where the scan agrees with it slid over less than `LocateConfig.slide_min_confidence`. `verdict` is the
        depth check's on `refined.pose` (its model raycast there is the one slid).

        Where ICP observed every direction, the pose is slid along the one it observed least
        (`Refinement.least`): a channel open side up, its length pinned only by the end faces,
        was left 3 mm along it by a rough pose that far off, beyond the reach of ICP's
        correspondences (2 mm), at 0.90; slid, the scan agrees with it at 1.00 (development
        channel rim-0007 of seeds 2600000: 3.1 mm off, picked).

        A part sampled as round is slid so only where two directions are left (its flat top up:
        a bushing standing on its flange, a washer lying flat); along one, `refine` slid it
        already (`slide_to_agree`). The last bushing of a sequence, standing by the bin's wall,
        its flange's far side in the wall's band of missing data, was laid 0.5 mm off by the
        outline and refused, 4.8 % seen covered where its flange's model lay on the ring's scan
        (development bushing seq01-0007 of seeds 2500000: no pick; the truth is accepted at 0.97).

        Refined again with the scan points near it there: ICP and the outline turn it (a
        channel's flat web and wall tops show ICP nothing of its turn about the vertical),
        and the slide, now on any gain and as far as they move a pose (`RefineConfig.max_shift_mm`),
        takes it back where the outline took it off (a channel slid right was laid on the edge
        of the band of missing data its far end lay in, 1.4 mm off, where 1 % less of its
        footprint agreed with the scan).
        """
        if self.symmetry.continuous and shown_directions(refined.weak).shape[1] < 2:
            return None
        directions = refined.weak if refined.unobserved else refined.least
        reach, agree_mm = self.config.rough.search_mm, self.config.verify.agree_mm
        pose = slide_in_plane(refined.pose, directions, state.heights, verdict.model_heights, state.calibration,
                              reach, agree_mm, self.config.refine.slide_min_gain)
        if pose is refined.pose or self.verdict(state, pose).confidence < self.config.slide_min_confidence:
            return None
        again = self.refined_from(state, pose)
        if again is None:
            return None
        if again.unobserved:
            again.pose = slide_in_plane(again.pose, again.weak, state.heights,
                                        self.model.heights(again.pose, state.calibration), state.calibration,
                                        self.config.refine.max_shift_mm, agree_mm, min_gain=0.0)
        return again

    def may_climb(self, verdict: Verdict) -> bool:
        """Whether a refined pose's verdict asks for `climbed`: accepted, not sure, seen through over more than
        `LocateConfig.climb_min_violated`, and of a part not sampled as round (its axis is slid along by `refine`)."""
        return verdict.accepted and verdict.confidence < self.config.verify.sure_confidence \
            and verdict.violated > self.config.climb_min_violated and not self.symmetry.continuous

    def climbed(self, state: ScanState, refined: Refinement, verdict: Verdict) -> tuple[Refinement, Verdict] | None:
        """The refined pose moved along the directions ICP observed least to where the depth check agrees with it
        most and refined again from there, and the verdict on it, accepted or not; None where the move gains no more
        than `LocateConfig.climb_min_gain`. `verdict` is the depth check's on `refined.pose`.

        A compass search: from the pose, a step of a pixel pitch along each direction
        (`shown_directions` of the unobserved ones, or the one observed least) both ways, and
        with two directions along their diagonals too; the pose moves to the step the scan agrees
        with most while that is more than where it stands, then so by half steps, as far in all as
        the NCC search may have put it off (`RoughConfig.search_mm`). `slide_in_plane` counts the
        footprint's agreeing pixels, which over a channel's length are flat within 1 %: a channel
        open side up, one end under a neighbour's edge and the other beside missing data, was left
        2.0 mm along its length off its cover by the rough pose, where ICP observes nothing,
        accepted at 0.92 (2.2 % seen through at its far end) and picked (development channel
        rim-0006 of seeds 3000000: confidently wrong). The depth check's agreement along the
        length rises to the truth (0.95, 4 % covered: refused) and falls 0.007-0.015 a pixel
        beyond it. A pose moved so is refused where the scan shows it covered there: where it lies
        is where the scan agrees with it most, not where the scan accepts it. A web facing up
        leaves two directions, and its agreement a ridge between them that a search along one and
        then the other stops on (development channel seq04-0004 of seeds 2700000: 1.08 mm off
        there, 0.31 mm by the diagonals). Moved, the pose is refined again (as `slid` does): the
        move only translates it, and a channel turned a degree was moved from 1.24 to 0.93 mm off,
        where the scan agreed with it at 1.00; refined there, 0.24 mm (development channel
        pile-0000 of seeds 2500000).
        """
        directions = shown_directions(refined.weak if refined.unobserved else refined.least)
        steps = list(directions.T)
        if len(steps) == 2:
            steps += [(steps[0] + steps[1]) / np.sqrt(2), (steps[0] - steps[1]) / np.sqrt(2)]
        steps = [sign * step for step in steps for sign in (1.0, -1.0)]
        pitch = max(state.calibration.x_pitch_mm, state.calibration.y_pitch_mm)
        pose, best, travelled = refined.pose, verdict, 0.0
        for length in (pitch, pitch / 2):
            while steps and travelled < self.config.rough.search_mm:
                trials = []
                for step in steps:
                    trial = pose.copy()
                    trial[:3, 3] += length * step
                    trials.append((trial, self.verdict(state, trial)))
                trial, trial_verdict = max(trials, key=lambda t: t[1].confidence)
                if trial_verdict.confidence <= best.confidence:
                    break
                pose, best = trial, trial_verdict
                travelled += length
        if best.confidence <= verdict.confidence + self.config.climb_min_gain:
            return None
        again = self.refined_from(state, pose)
        if again is None:
            return replace(refined, pose=pose), best
        return again, self.verdict(state, again.pose)

    def slid_better(self, slid, verdict) -> bool:
        """Whether a slid pose's verdict (`slid`) is taken over the verdict on the pose it was slid from: accepted,
        agreed with more, and seen covered and overhung together over no more than `VerifyConfig.max_covered`.

        Slid to where its footprint agrees with the scan most, a pose may go under a
        neighbour's edge, and the depth check sees little of a cover that lies in its
        shadow: a bracket 3.8 % covered in truth, posed right at 0.93 (2.8 % seen covered,
        1.2 % overhung), and one 2.6 % covered at 0.99 (1.0 % seen, 2.2 % overhung) were
        picked from crowded piles with no free part, where the poses they were slid from
        had been refused (development bracket crowded-0003 of seeds 2200000, seq00-0005 of
        2400000). Neither of the free parts the slide brought right was overhung; a channel
        slid to 0.4 mm off its truth is seen covered over 2 % where its thin walls miss their scan.
        """
        return slid.accepted and slid.confidence > verdict.confidence \
            and slid.covered + slid.overhung <= self.config.verify.max_covered

    def source_points(self, state: ScanState, pose: np.ndarray) -> np.ndarray:
        """Scan points near the model at `pose`: within its dilated footprint and close to its surface."""
        window = self.model.window(pose, state.calibration)
        model = self.model.heights(pose, state.calibration)[window]
        footprint = np.isfinite(model)
        if not footprint.any():
            return np.zeros((0, 3))
        heights = state.heights[window]
        near = compiled.dilate(footprint, self.config.source_margin_px)
        close = (near & np.isfinite(heights) & ~state.exclude[window]
                 & (np.abs(heights - edge_heights(model)) <= self.config.source_depth_mm))
        return organized_points(state.heights, state.calibration)[window][close]

    def rank(self, pick: PoseEstimate) -> tuple[bool, bool, bool, bool, float]:
        """Picks come in this order (and top down as found where it ties): those not `doubtful` first; of the
        doubtful, one seen covered and overhung together over no more than `LocateConfig.max_ranked_cover`
        before one seen so over more, then one whose pose the scan shows before an `ambiguous` one, one that
        explains at least `LocateConfig.min_ranked_explanation` of the pixels segmented for it before one that
        does not, and then the one the scan shows covered and overhung over less of its footprint, a shadowed
        pixel counting for `LocateConfig.shadow_weight` of a covered one.

        A pose that may be the other of two is wrong half the time, a part perhaps covered
        by a few percent of its footprint is mostly free (development seeds 140000 and
        150000: four channel scans whose only unambiguous picks were doubtful). Covered is
        seen; shadowed is only possible: a free bolt beside a higher neighbour or the bin's
        wall is shadowed over a few percent with nothing on it, and top down, the first of
        the doubtful picks was a bolt something lay on in four of the bolt's 240 piles
        (development seeds 50000: rim-0009 covered 1.9 % against a free bolt's 0.0 %, 4.5 %
        shadowed). But a fifth of a footprint in shadow is likelier covered than a few percent
        seen (development channel standing-0003 of seeds 1200000: 0.3 % covered, 21 % shadowed,
        30 % covered in truth, was picked before a free channel 1.2 % covered, 1.8 % shadowed).
        Less covered is no sign of right, though: a bracket posed 42 mm off, explaining 38 % of
        its segment, 0.9 % shadowed, came before two right ones 2.0 % and 3.8 % shadowed that
        explained theirs (development bracket pile-0006 of seeds 1200000). But a free part's
        segment often holds a neighbour, and its steep faces leave much of it without data:
        taken at `explains` (the depth check's 0.8), the rule put a bracket 2 % covered that
        explained its segment before the free one found 0.07 mm off that explained 61 % of
        its own (fresh bracket crowded-0008 of seeds 2300000, confidently wrong). Replayed
        over the first picks of 960 development scans (bracket 1500000-1800000, channel and
        plate 1100000-1300000), a bound of 0.5 changes no pick's outcome, 0.4 one for the worse.

        A pick seen covered over a few percent, as its outline is overhung, is seldom free, and
        an ambiguous one is the other of two poses: a channel 4 % covered in truth (3.0 % seen,
        1.1 % overhung) came before a free one, right and flagged ambiguous, 0.5 % shadowed
        (fresh channel crowded-0003 of seeds 2500000, confidently wrong); a bracket 3 % covered
        in truth, seen covered 1.2 % and overhung 1.2 %, before a free one 12 % in shadow (fresh
        bracket pile-0000 of seeds 2500000, confidently wrong: overhung counted with covered, it
        comes after). Replayed over the picks of 880 development scans (bracket, channel and
        plate of seeds 2200000-2500000) with the bound anywhere from 2.0 to 3.0 %, those two first
        picks change and no other; at 1.5 % one right first pick goes wrong.
        """
        doubtful = self.doubtful(pick)
        if not doubtful:
            return False, False, False, False, 0.0
        seen = pick.covered + pick.overhung
        unexplained = self.explains_less_than(pick, self.config.min_ranked_explanation)
        return (True, self.seen_covered_much(pick), pick.ambiguous, unexplained,
                seen + self.config.shadow_weight * pick.shadowed)

    def seen_covered_much(self, pick: PoseEstimate) -> bool:
        """Whether the scan shows the pick covered and overhung together over more than
        `LocateConfig.max_ranked_cover` (`rank`, `covered_and_ambiguous`)."""
        return pick.covered + pick.overhung > self.config.max_ranked_cover

    def explains_less_than(self, pick: PoseEstimate, share: float) -> bool:
        """Whether the pick's `explanation_score` is below `share` (a part sampled as round always explains its
        segment: `explains`)."""
        return pick.explanation is not None and not self.symmetry.continuous and pick.explanation < share

    def refused(self, pick: PoseEstimate) -> bool:
        """Whether a pose accepted by the depth check is still no pick: doubtful and explaining little of its segment
        (`explains_little`), agreed with too little for what it leaves unexplained (`too_unsure`), or ambiguous
        where the scan shows something on it (`covered_and_ambiguous`).

        Refused where it is accepted, not after the candidates, the search goes on for a pick:
        refused at the end, a pose that was not doubtful had ended the search (`max_picks`),
        and the scan was left with no pick where a later candidate held a free part."""
        return self.explains_little(pick) or self.too_unsure(pick) or self.covered_and_ambiguous(pick)

    def covered_and_ambiguous(self, pick: PoseEstimate) -> bool:
        """Whether the pick is `ambiguous` and seen covered and overhung together over more than
        `LocateConfig.max_ranked_cover` (`seen_covered_much`).

        Either alone is common in a right pick, both together are not: a bracket's flat leg,
        its other leg hidden below, was posed with that leg turned down along another edge,
        26 mm off the bracket it lay on, agreed with at 0.97, seen covered 2.9 % and
        overhung 3.4 % (fresh bracket crowded-0003 of seeds 2900000, confidently wrong). Of
        the ranked picks of every part in development scans (seeds 2400000-2800000), the
        five ambiguous ones seen so over 2.5 % were all wrong, the 93 ambiguous right ones
        seen so over 2.3 % at most; the four ambiguous first picks were right and seen so
        over none.
        """
        return pick.ambiguous and self.seen_covered_much(pick)

    def explains_little(self, pick: PoseEstimate) -> bool:
        """Whether the pick is doubtful and its `explanation_score` below `min_doubtful_explanation`: the scan may
        show something on it, and most of the pixels segmented for it are not its own.

        Either alone is common in a right pick (a free part beside a higher one is shadowed; a
        segment often holds a neighbour's pixels), both together less so. Of the first picks of
        development bracket scenes (seeds 1500000-1800000, 427 scans, the sequences 1 to 9
        that the benchmark does not run among them) that were doubtful and did not explain
        their segment, those scoring 0.04 and 0.22 lay 30-40 mm from any part (sequences of
        1500000), those from 0.31 up were right but for one at 0.40 (a part something lay
        on) and one at 0.45 (1.2 mm off); the threshold of 0.5 first taken from 1500000 alone
        would have refused three right picks of 1600000-1800000. A part sampled as round
        always explains its segment (`explains`).
        """
        return self.doubtful(pick) and self.explains_less_than(pick, self.config.min_doubtful_explanation)

    def too_unsure(self, pick: PoseEstimate) -> bool:
        """Whether the pick does not explain its segment (`explains`) and the scan agrees with it less than
        `min_unexplaining_confidence`.

        Of the 2 892 picks development scans found with `max_picks` unbounded (the bracket's of
        seeds 1500000-1800000 with ten sequences each, the channel's and plate's of
        1100000-1300000), the 22 below 0.90 all left their segment unexplained, and 18 of them
        were wrong (a pose on no part, or on one something lay on), one right; from 0.90 to
        0.92, 9 right and 4 wrong. No first pick of those scans changes. Fresh
        bracket seq03-0000 of seeds 2100000 (a bracket leaning on the bin's wall, its upper end
        in the wall's shadow) was picked so: a view turned end for end over the face the scan
        shows, 18 mm off, at 0.88, explaining 0.42 of its segment.
        """
        return (self.explains_less_than(pick, self.config.verify.min_confidence)
                and pick.confidence < self.config.min_unexplaining_confidence)

    def searched(self, candidate: Candidate, estimate: PoseEstimate | None, accepted: bool,
                 score: float) -> np.ndarray:
        """The pixels a candidate's search is done with, set aside from the search for further parts: its mask and
        the pose's footprint; of a pose accepted that does not explain its segment (`explains`), the footprint only.

        The rest of such a segment is other parts, which a mask over several hides from every later candidate
        (development bracket rim-0003 of seeds 1400000: one mask over three brackets, the two free ones and one
        beneath them; the one beneath was found, doubtful, explaining 27 % of the mask, and the free two set
        aside with it: the doubtful one was picked). A pose refused explains nothing for certain: its candidate
        is set aside whole, but for the pieces `spares` leaves to later candidates."""
        if estimate is None:
            return candidate.mask
        if accepted and not self.explains(score):
            return estimate.footprint
        return candidate.mask | estimate.footprint

    def spares(self, state: ScanState, candidate: Candidate, grouping: np.ndarray, found: PoseEstimate | None,
               accepted: bool) -> bool:
        """Whether a piece of a candidate is left to later candidates where the candidate is refused: the depth check
        accepted the pose found from it, which was refused only as not sure (`surely`: a piece is a guess at a
        part's extent).

        Segmented again on its own, a piece is a grouping the algorithms made, and a pose of it
        is taken as any is: a channel, its scan full of dropouts, was posed right from a piece of
        the first candidate's mask at 0.95 (not sure), refused, set aside with the mask, and the
        scan got no pick (development channel crowded-0000 of seeds 2600000)."""
        return (found is not None and not accepted and candidate.is_piece(grouping)
                and self.verdict(state, found.pose).accepted)

    def floor_top(self, state: ScanState) -> float | None:
        """The height (mm) below which nothing but the floor lies: the floor and `floor_clearance_mm` (no part lies
        so low); None where no floor is known."""
        return None if state.floor_mm is None else state.floor_mm + self.config.floor_clearance_mm

    def on_the_floor(self, state: ScanState, candidate: Candidate) -> bool:
        """Whether the candidate's top lies within `floor_clearance_mm` of the floor: nothing but floor is left."""
        floor_top = self.floor_top(state)
        return floor_top is not None and candidate.top_mm < floor_top

    def candidate_budget(self, result: LocateResult) -> int:
        """How many candidates the scan may examine: `max_candidates`, and `doubt_candidates` more while it has
        no pick that is not doubtful."""
        in_doubt = all(self.doubtful(p) for p in result.picks)
        return self.config.max_candidates + (self.config.doubt_candidates if in_doubt else 0)

    def doubtful(self, pick: PoseEstimate) -> bool:
        """Whether something may lie on the pick (covered where seen, shadowed by something higher, or its
        outline overhung by it), or its pose is ambiguous."""
        return pick.covered + pick.shadowed + pick.overhung > self.config.verify.max_doubt or pick.ambiguous

    def turn_over(self, state: ScanState, estimate: PoseEstimate, grouping: np.ndarray,
                  score: float) -> PoseEstimate:
        """The pick, or the pick turned over about one of the part's own axes where the scan shows that instead;
        flagged ambiguous where the scan cannot tell a turned-over pose from it.

        The scanner sees a part from above only, and NCC ranks views by their top: a plate
        upside down or on its edge, a U-channel on its side opening left or right, or an
        angle bracket with its short leg up and its long leg hanging from one edge or the
        other, or bent back under it, shows nearly or exactly the same top. The pick is
        refined once more (`settle`) and kept so where that explains the scan better
        (`explanation_score` against `score`). Each half turn about an axis of the part
        that is not one of its symmetries (`turnovers`), about the middle of what the scan
        shows of the pick (`seen_centre`) and about the part's middle (`turned_over`),
        seated on the scan (`seated`), is refined and verified like a hypothesis. The two
        are then weighed where they differ only (`told_apart`): judged on their whole
        footprints, a pose a pixel off its rival scores a few percent less for that alone
        (development channel pile-0000: right to 1.1 mm, replaced by its turnover 19 mm off).
        A turnover the scan shows replaces the pick; one it cannot tell from the pick, that
        moves the part by more than `ambiguity_mm` (least over its symmetries, at the
        farthest vertex), makes the pick ambiguous.
        """
        best, verdict = estimate, self.verdict(state, estimate.pose)
        # the pick refined once more, as each turned-over pose is: a turnover that only had a second refinement
        # would otherwise seem to explain the scan better than the pick it came from
        settled = self.settle(state, estimate.pose, verdict)
        if settled is not None and (settled_score := explanation_score(settled[1], grouping)) > score:
            best, verdict = self.replaced(estimate, *settled, settled_score), settled[1]
        rivals, turned = self.turned_over(state, best.pose, verdict), False
        for refined, other in rivals:
            if self.told_apart(state, verdict, other) == 2:
                best = self.replaced(estimate, refined, other, explanation_score(other, grouping))
                verdict, turned = other, True
        if turned:
            # replaced by a turnover: the pick as it is turned back from there, registered as well as the turnover
            # is, rather than as ICP left it (development standing-0007: a channel on its side, its pick 1 mm off,
            # was told apart from its turnover by that alone)
            rivals += self.turned_over(state, best.pose, verdict)
        best.ambiguous = any(
            mssd(refined.pose, best.pose, self.check_points, self.database.mesh_symmetry) > self.config.ambiguity_mm
            and self.told_apart(state, verdict, other) != 1
            for refined, other in rivals + ([] if settled is None else [settled]))
        return best

    def turned_instead(self, state: ScanState, estimate: PoseEstimate,
                       grouping: np.ndarray) -> tuple[PoseEstimate, bool, float] | None:
        """A refused pose that the scan mostly agrees with, turned over (`turned_over`): the turnover the scan
        agrees with surely (`VerifyConfig.sure_confidence`) and explains best, as (estimate, True, score); None if
        there is none.

        NCC ranks views by the face they show, and the best view of a bracket's leg may put
        its other leg on the wrong edge, over another part: refused as covered, though the
        scan agreed with 95 % of it, while the true pose (its other leg standing up at the
        far edge, a sliver segmented apart) was never among the hypotheses (development
        bracket seq00-0004 of seeds 160000: no pick, a free bracket left in the bin).
        """
        best = None
        for refined, verdict in self.turned_over(state, estimate.pose, self.verdict(state, estimate.pose)):
            if verdict.confidence < self.config.verify.sure_confidence:
                continue
            score = explanation_score(verdict, grouping)
            if best is None or score > best[2]:
                best = (self.replaced(estimate, refined, verdict, score), True, score)
        return best

    def turned_over(self, state: ScanState, pose: np.ndarray, verdict) -> list:
        """Every turnover of `pose` (`turnovers`), about the middle of what the scan shows of it (`seen_centre`,
        from its `verdict`) and about the middle of the part, seated on the scan, refined and verified (`settle`):
        those the scan accepts. A turnover the scan mostly refutes before ICP is not refined
        (`LocateConfig.turnover_min_confidence`).

        About the part's middle, a half turn leaves its outline where it is: a plate leaning on
        the rim or standing on its edge, its holes out of the scanner's sight, shows the same
        from above upside down. Turned about the middle of its top edge only, it moved 7-46 mm
        and was refused, and the plate upside down was picked at 1.00, not flagged ambiguous
        (development plate rim-0001 and crowded-0004 of seeds 500000). A half turn about
        points less than half ICP's reach apart lands within its reach of the other, and
        refined, where the other does: the part's middle is tried only farther from the
        seen one (tried about both every time, the plate's scans took 1.37 times as long).
        """
        centres = [self.seen_centre(state, pose, verdict.agree)]
        if np.linalg.norm(centres[0] - self.middle) > self.config.refine.max_shift_mm / 2:
            centres.append(self.middle)
        accepted = []
        for centre in centres:
            for turn in self.turnovers:
                start = self.seated(state, turned_about(pose, turn, centre))
                given = self.verdict(state, start)
                if given.confidence >= self.config.turnover_min_confidence \
                        and (found := self.settle(state, start, given)) is not None:
                    accepted.append(found)
        return accepted

    def shows_rather(self, state: ScanState, first: PoseEstimate, second: PoseEstimate) -> bool:
        """Whether the scan shows `second` rather than `first` where the two differ (`told_apart`)."""
        return self.told_apart(state, self.verdict(state, first.pose), self.verdict(state, second.pose)) == 2

    def told_apart(self, state: ScanState, first, second) -> int:
        """Which of two verdicts' poses the scan shows where they differ (`verify.compare_poses`): 1 or 2 where it
        gives one of them `decisive_mm2` and `decisive_share` of those pixels more than the other, else 0."""
        comparison = compare_poses(state.heights, first.model_heights, second.model_heights, self.config.verify)
        pixel_mm2 = state.calibration.x_pitch_mm * state.calibration.y_pitch_mm
        needed = max(self.config.decisive_mm2 / pixel_mm2, self.config.decisive_share * comparison.pixels)
        if comparison.first - comparison.second >= needed:
            return 1
        if comparison.second - comparison.first >= needed:
            return 2
        return 0

    def seen_centre(self, state: ScanState, pose: np.ndarray, agree: np.ndarray | None) -> np.ndarray:
        """The middle of the part's surface where the scan agrees with `pose` (`agree`), in the model frame (3,);
        where it agrees nowhere, the middle of the part's bounding box.

        A half turn about an axis through it leaves what the scan shows where it is: the
        face up of a bracket's short leg stays in place while its long leg moves from one
        edge to the other; a U-channel on its side opens the other way on the same wall.
        """
        if agree is None or int(agree.sum()) < MIN_SOURCE_POINTS:
            return self.middle
        points = organized_points(state.heights, state.calibration)[agree]
        inverse = np.linalg.inv(pose)
        return (points @ inverse[:3, :3].T + inverse[:3, 3]).mean(axis=0)

    def seated(self, state: ScanState, pose: np.ndarray) -> np.ndarray:
        """`pose` moved up or down by the median height difference between the scan and the posed model, where
        both are seen: as a template is placed (`rough.placement_hypothesis`), so that ICP starts within its
        reach of a part turned over about a point off its middle height."""
        model = self.model.heights(pose, state.calibration)
        seen = np.isfinite(model) & np.isfinite(state.heights) & ~state.exclude
        if not seen.any():
            return pose
        seated = pose.copy()
        seated[2, 3] += float(np.median(state.heights[seen] - model[seen]))
        return seated

    def settle(self, state: ScanState, pose: np.ndarray, given=None):
        """`pose` refined and verified: (the refinement, its verdict), or None if the scan refutes it or shows too
        little of it. `given`: the verdict of `pose` itself, if already at hand.

        Where the scan agrees with `pose` itself better than with its refinement (its
        confidence less what it contradicts, `agreement`), `pose` is kept (with the
        refinement's fitness and residual, which `replaced` carries on): the poses settled
        here (a pick, its turnovers) start close, and ICP on a flat face holds its turn and
        slide by the outline alone. A plate's turnover that landed 0.4 mm from the truth at
        0.98 was refined 4 mm away (1.8 mm once laid on its outline) and refused, and the
        pick, the plate upside down at 0.95, was kept (development plate pile-0001 of seeds
        400000).
        """
        refined = self.refined_from(state, pose)
        if refined is None:
            return None
        verdict = self.verdict(state, refined.pose)
        given = self.verdict(state, pose) if given is None else given
        if given.accepted and (not verdict.accepted or agreement(given) > agreement(verdict)):
            refined.pose, verdict = pose.copy(), given
        if not verdict.accepted:
            return None
        return refined, verdict

    @staticmethod
    def replaced(estimate: PoseEstimate, refined, verdict, explanation: float) -> PoseEstimate:
        """`estimate` with the pose of another refinement, its verdict and its `explanation_score`."""
        return replace(estimate, pose=refined.pose, fitness=refined.fitness, rmse_mm=refined.rmse_mm,
                       confidence=verdict.confidence, covered=verdict.covered, shadowed=verdict.shadowed,
                       overhung=verdict.overhung, unobserved_dof=refined.unobserved, footprint=verdict.footprint,
                       explanation=explanation)

    def verdict(self, state: ScanState, pose: np.ndarray):
        """The depth check of `pose` in this scan."""
        return verify_pose(state.heights, self.model, pose, state.calibration, self.config.verify, state.camera,
                           state.floor_mm)

    def rotation_distance(self, a: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Angles from rotation `a` to each of `others` (C, 3, 3), up to the part's symmetry, for `rough.distinct`:
        by `rotation_distances_deg`, and where one lies within `ANGLE_TIE_DEG` of `RoughConfig.distinct_deg` by
        `rotation_error_deg`: on a sampling grid many pairs of templates lie exactly that far apart, and the
        numbers that decide those ties are the ones that always did (the same hypotheses)."""
        angles = rotation_distances_deg(a, others, self.symmetry)
        for i in np.nonzero(np.abs(angles - self.config.rough.distinct_deg) < ANGLE_TIE_DEG)[0]:
            angles[i] = rotation_error_deg(a, others[i], self.symmetry)
        return angles


class StageTimer:
    """Wall-clock milliseconds per pipeline stage: ``with timer("ncc"): ...``."""

    def __init__(self):
        self.start = time.perf_counter()
        self.spent = {"segment": 0.0, "ncc": 0.0, "icp": 0.0}

    @contextmanager
    def __call__(self, stage: str):
        began = time.perf_counter()
        try:
            yield
        finally:
            self.spent[stage] = self.spent.get(stage, 0.0) + (time.perf_counter() - began) * 1e3

    def totals(self) -> dict:
        totals = {stage: round(ms, 2) for stage, ms in self.spent.items()}
        totals["total"] = round((time.perf_counter() - self.start) * 1e3, 2)
        return totals


def skipped_turn_deg(sampled, mesh) -> float:
    """The turn about the axis that the sampling took as a symmetry but the mesh does not have (0 if none).

    The bolt is sampled as if round about its axis, but its head is a hexagon: the
    turn to search is one period of the mesh's own symmetry, 60 degrees.
    """
    if not sampled.continuous or mesh.continuous:
        return 0.0
    same_axis = abs(float(np.dot(sampled.axis, mesh.axis))) > 1 - 1e-6
    return 360.0 / mesh.order if same_axis and mesh.order > 1 else 360.0


def polygon_turn_deg(symmetry) -> float:
    """The period of the turns about an axis a part is n-fold symmetric about, n of 3 or more (0 if none).

    NCC tells such a part's turns about that axis apart by its corners alone, and the rough
    pose may be off about it by up to half the period: a hex nut lying flat, its rough pose
    21 deg off about its axis, was turned back by ICP and the turn bounded at three sampling
    steps (15 deg), which left it 6 deg off, 1.07 mm at a corner (fresh nut seq00-0004 of
    seeds 2900000); bounded at half the period, 0.32 mm.
    """
    return 0.0 if symmetry.continuous or symmetry.order < 3 else 360.0 / symmetry.order


def locate(scan: Scan, database: TemplateDatabase, config: LocateConfig | None = None) -> list[PoseEstimate]:
    """Ranked, refined poses of the parts to pick in `scan`; an empty bin gives an empty list.

    Parameters
    ----------
    scan : Scan
    database : TemplateDatabase
        Built for the scan's calibration (pixel pitch); refused otherwise.
    config : LocateConfig, optional

    Returns
    -------
    list of PoseEstimate
        Best pick first.
    """
    return _locator(database, config).locate(scan).picks


_LOCATORS: dict[tuple[int, int], Locator] = {}


def _locator(database: TemplateDatabase, config: LocateConfig | None) -> Locator:
    """A `Locator` per database and config, kept for repeated calls."""
    key = (id(database), id(config))
    cached = _LOCATORS.get(key)
    # ids are reused once an object is gone: the cached Locator must hold these very objects
    if cached is None or cached.database is not database or (config is not None and cached.config is not config):
        _LOCATORS.clear()
        _LOCATORS[key] = Locator(database, config)
    return _LOCATORS[key]
