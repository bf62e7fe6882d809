"""Pipeline configuration: pydantic v2 sections, loadable from YAML with partial overrides.

Like kiss-icp's config, each stage owns a section; a YAML file only needs the keys it changes::

    keyframes: {distance_m: 0.5}
    loop_closure: {enabled: false}

Unknown keys are an error naming the key.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from radarslam.backend.chi2 import chi2_quantile
from radarslam.backend.ekf import EkfConfig
from radarslam.errors import RadarSlamError
from radarslam.frontend import FrontendConfig
from radarslam.yamlio import load_yaml


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


@functools.lru_cache(maxsize=64)
def _chi2_3dof(probability: float) -> float:
    """The chi-square(3) quantile of a gate's probability: a 3-dof Mahalanobis distance squared.
    Cached by probability: the gates read it per candidate, and a property keyed by the field's
    value stays derived from it when the field changes."""
    return chi2_quantile(probability, 3)


class OracleConfig(_Section):
    """Scans built from the simulator's labelled scatterers (an ablation, no DSP)."""

    #: range noise as a fraction of the mode's range resolution (1-sigma)
    range_sigma_res: float = 0.5
    #: azimuth noise (deg, 1-sigma)
    azimuth_sigma_deg: float = 0.5
    #: ego-velocity noise (m/s, 1-sigma per axis)
    velocity_sigma_mps: float = 0.02
    include_ghosts: bool = True
    #: one detection per cell of range resolution x this azimuth width (deg)
    azimuth_cell_deg: float = 4.0
    #: at most this many detections per mode and frame (the strongest), like a CFAR list
    max_points_per_mode: int = 30
    seed: int = 0


class FrontendSection(_Section):
    """Where the stationary scans come from.

    ``auto``: the DSP front-end on cubes when the log has cubes, the log's points otherwise;
    ``cubes`` / ``points`` force one; ``oracle`` uses the simulator's scatterers (ablation).
    """

    source: Literal["auto", "cubes", "points", "oracle"] = "auto"
    dsp: FrontendConfig = Field(default_factory=FrontendConfig)
    oracle: OracleConfig = Field(default_factory=OracleConfig)
    #: height band (m, radar frame) kept when projecting 3D points to the plane
    z_min_m: float = -0.5
    z_max_m: float = 0.5
    min_range_m: float = 0.2
    #: the point modes whose Doppler gives the radar's forward speed (v_x) to the EKF, when a
    #: scan also holds points of other modes; the fused scan's v_y, conditioned on that v_x,
    #: keeps the wide short-mode aperture for the lateral velocity. The short mode's v_x reads
    #: 0.2-0.6 % low on the train scenes (Doppler leaking from stronger reflectors beyond its
    #: FOV through the 4-element beam), the long mode's (with the points both modes saw)
    #: 0.04-0.2 %, the fused scan's 0.12-0.38 % (docs/tuning.md, branch ego6). Empty (default):
    #: the fused scan's velocity as it is. ["long", "both"] makes the EKF better on the train
    #: families, but the built-in corridor's SLAM and map worse with the registration map rebuilt
    #: from the graph (docs/tuning.md, "Lead, session 10"), so it is not the default.
    speed_modes: list[Literal["long", "short", "both"]] = Field(default_factory=list)
    #: a speed point (of ``speed_modes``, within the long mode's FOV) with another point of the
    #: scan beyond that FOV within this range difference (m) is left out of the speed fit: the
    #: reflector's Doppler leaks into its beam and reads low. 0 (default): keep all. 0.15 (1.5
    #: long range cells) took the train scenes' v_x error from -0.101 to -0.076 %, but the
    #: built-in loop at RANSAC seed 0 then kept a false closure (docs/tuning.md, branch ego6)
    speed_same_range_m: float = Field(0.0, ge=0.0)
    #: worker processes that run the DSP front-end's state-free half (reading and decoding the
    #: cubes, range-Doppler, CFAR, angles, fusion) ahead of the loop, which keeps the stateful
    #: half (ego-velocity with the EKF hint, mover memory); the scans are the same bit for bit.
    #: 0: all in this process. "auto": 1 on a machine with more than one core when the log is a
    #: native cube log (the workers read the cubes themselves), else 0.
    workers: Literal["auto"] | Annotated[int, Field(ge=0)] = "auto"
    #: frames handed to the workers ahead of the loop at most (bounds the memory held in flight:
    #: a result is ~30 kB, a piped frame 4 MB); enough to cover a keyframe's registration (~0.1 s)
    prefetch_frames: int = Field(16, ge=1)


class KeyframeConfig(_Section):
    distance_m: float = 0.5
    rotation_deg: float = 15.0
    time_s: float = 5.0
    #: a keyframe scan with fewer points is not registered (its odometry factor still enters)
    min_points: int = 20
    #: the keyframe's scan: the stationary points of every frame since the previous keyframe,
    #: motion-compensated (True: one radar frame holds tens of points), or the keyframe's own
    #: frame alone (False: one laser scan covers the scene, and the in-between scans would only
    #: grow the scan every registration and verification pays for); the frames in between keep
    #: their poses by interpolation either way
    accumulate: bool = True


class RegistrationConfig(_Section):
    voxel_size_m: float = 0.15
    max_range_m: float = 25.0
    max_points_per_voxel: int = 20
    max_iterations: int = 100
    convergence_criterion: float = 1e-4
    #: kiss-icp adaptive threshold: initial value (m) and minimum motion to update it
    initial_threshold_m: float = 0.1
    min_motion_m: float = 0.05
    #: accept: inlier fraction, minimum inliers, and the probability of the 3-dof Mahalanobis
    #: gate of the registration against the EKF increment
    min_fitness: float = 0.5
    min_inliers: int = 15
    inlier_distance_m: float = 0.3
    gate_probability: float = Field(0.999, gt=0.0, lt=1.0)
    #: covariance: map neighbourhood of a correspondence (radius, count), point noise, caps
    neighbourhood_m: float = 0.5
    neighbourhood_k: int = 10
    #: the point-to-distribution polish's own neighbourhood (radius m, count; 0: the one
    #: above, which the covariance keeps). Where the map has seen one stretch of wall more
    #: often than the next, a neighbourhood's mean sits on the side seen more often and pulls
    #: the scan back, the more the wider it is (bench/registration_bias.py). Off by default:
    #: 0.3 m / 6 with ``multistart_pose`` "guess" made the train families better and the
    #: built-in corridor's map worse (docs/tuning.md "Lead, session 15")
    polish_neighbourhood_m: float = Field(0.0, ge=0.0)
    polish_neighbourhood_k: int = Field(6, ge=1)
    point_sigma_m: float = 0.03
    #: a line-like map neighbourhood (spread along its principal axis more than
    #: ``line_elongation`` times the spread across, point noise included) is given at least
    #: this sigma (m) along that axis in the covariance and/or the point-to-distribution cost
    #: (``line_along_for``): a wall constrains across itself, not along (0: off, the scatter's
    #: own). Off by default: 1.0 on the covariance made the train families better at 2000
    #: frames and worse at 800 (docs/tuning.md "Branch slam10")
    line_along_sigma_m: float = Field(0.0, ge=0.0)
    line_elongation: float = Field(3.0, gt=1.0)
    #: where: every line-like neighbourhood ("all") or only those at a wall's end, their mean
    #: one-sided along the axis ("end": registration.WALL_END_OFFSET_SPREADS)
    line_along_at: Literal["all", "end"] = "all"
    #: which uses it: the alignment's point-to-distribution cost and the covariance ("both"),
    #: the cost alone (the alignment, the covariance from the scatter) or the covariance alone
    line_along_for: Literal["both", "cost", "covariance"] = "covariance"
    #: thin and index only the part of the local map the scan can reach for those statistics
    #: (the same answers: a query beyond it widens to the whole map; registration.MapDistributions)
    crop_map_statistics: bool = True
    max_sigma_m: float = 2.0
    max_sigma_rad: float = 0.3
    min_sigma_m: float = 0.005
    min_sigma_rad: float = 0.0005
    #: extra ICP starts shifted by this (m) along/across the heading (0: off); solutions with
    #: at least multistart_ratio of the best inlier count are averaged, their spread is added
    multistart_radius_m: float = 0.3
    multistart_ratio: float = 0.95
    #: the pose the registration returns: the mean of those solutions ("mean") or the one from
    #: the guess itself when it is among them ("guess"); the spread is added either way
    multistart_pose: Literal["mean", "guess"] = "mean"
    #: points of an accumulated scan within one such cell count as one measurement (0: off)
    independent_cell_m: float = 0.5
    #: after kiss-icp's point-to-point ICP: "distribution" refines each solution by Gauss-Newton
    #: on the point-to-distribution cost (heading no longer sticks to the EKF guess), "none" off
    refine: Literal["distribution", "none"] = "distribution"
    #: scan points (at the guess) whose map neighbourhood is one-sided, its mean more than this
    #: many standard deviations along its principal axis from the point (the end of a wall the
    #: map has seen so far, where a point-to-distribution residual pulls the scan back into the
    #: map), are left out of the alignment; the whole scan still enters the map (0: off)
    edge_offset_sigmas: float = Field(0.0, ge=0.0)
    #: what that offset is measured from: the point itself ("point": every one-sided spot of
    #: the map) or the mean of the scan's own neighbourhood of the point ("scan": only where the
    #: map ends and the scan goes on; a wall end the scan sees too stays in; docs/tuning.md walls9)
    edge_reference: Literal["point", "scan"] = "point"
    #: scan points farther than this (m) from the robot are left out of the alignment (ICP,
    #: polish, inliers, covariance; the whole scan still enters the map), unless fewer than
    #: ``min_inliers`` would be left (0: off). Ahead, the map holds what the earlier keyframes
    #: saw, which ends a keyframe spacing short of the scan's own reach. Off by default: at
    #: 15 m it took the uncapped oracle's along-corridor bias away, but made the DSP train
    #: logs' larger and their loops worse (docs/tuning.md "Branch reg11")
    scan_max_range_m: float = Field(0.0, ge=0.0)

    @property
    def gate_chi2(self) -> float:
        """``gate_probability`` as a chi-square(3) bound on the Mahalanobis distance squared."""
        return _chi2_3dof(self.gate_probability)


class GraphConfig(_Section):
    prior_sigmas: tuple[float, float, float] = (1e-3, 1e-3, 1e-4)
    robust_kernel: str = "cauchy"
    robust_param: float = 1.0
    isam2_relinearize_threshold: float = 0.1
    isam2_relinearize_skip: int = 10
    isam2_extra_updates: int = 0
    #: keyframes whose factors wait for one iSAM2 update (a read of the estimate, a closure
    #: or the final batch commits them earlier): each update walks the top of the Bayes tree
    #: whatever it brings, so on long logs fewer, larger updates cost less (docs/tuning.md)
    isam2_batch_keyframes: int = Field(10, ge=1)
    #: a closure that enters iSAM2: "now" (its update, with extra relinearisation steps, and
    #: the recent rows of the estimate re-read at once) or "next" (with the next commit: the
    #: next batch of keyframes, a loop candidate's search or a covariance, whichever comes
    #: first; a read of the rows iSAM2 has solved, as the local map's rebuild does, commits nothing)
    isam2_closure_commit: Literal["now", "next"] = "next"
    #: iSAM2 updates without new factors after a closure entered it (0: none). With
    #: ``isam2_relinearize_skip`` 10 iSAM2 relinearises only in every 10th update, so such an
    #: update is nearly always empty, while each still walks the Bayes tree (its cost grows with
    #: the graph); the relinearisation comes with the regular updates (docs/tuning.md, graph6)
    isam2_closure_extra_updates: int = Field(0, ge=0)
    #: loop closures in iSAM2 with the robust kernel (True) or as Gaussians (False, default)
    isam2_robust_loops: bool = False
    lm_max_iterations: int = 100
    #: final batch with loop closures: "gnc" (each closure checked against the loop-free
    #: graph's marginals, then graduated non-convexity, TLS, over the kept ones), "gated" (the
    #: gate, then LM with the kept ones as Gaussians) or "lm" (LM, robust kernel on closures)
    final_optimizer: Literal["gated", "gnc", "lm"] = "gnc"
    gnc_inlier_probability: float = 0.99
    #: what GNC solves: "whole" (the whole graph, each of its ~20 inner solves a solve of the
    #: whole lattice) or "closures" (the graph reduced to the closures' endpoints, the
    #: loop-free graph's information between them marginalised; then one Gauss-Newton solve
    #: of the whole graph with the closures kept, whose errors there confirm the decision or
    #: send GNC round again, linearised at that solution). The reduction is first-order in the
    #: correction: where the closures must bend metres of drift it can decide otherwise than
    #: "whole" (docs/tuning.md "Branch gnc10", "Branch graph11")
    gnc_scope: Literal["whole", "closures"] = "closures"
    #: probability of the final 3-dof check of each loop closure against the loop-free graph
    loop_gate_probability: float = Field(0.999, gt=0.0, lt=1.0)
    #: the chain's marginals are scaled by this in the loop gates: odometry and registration
    #: biases make the graph's drift larger than its covariance says; too large a scale lets a
    #: closure metres off along a hallway through (docs/tuning.md)
    loop_chain_cov_scale: float = 2.0
    #: floor added to the EKF increment covariance (m^2, m^2, rad^2) so it is never singular
    odometry_cov_floor: tuple[float, float, float] = (1e-6, 1e-6, 1e-8)
    #: the EKF increment covariance is multiplied by this: its wheel yaw-rate bias estimate
    #: leaves a heading error per keyframe of the order of its own sigma, which a graph must not
    #: take as exact (set against ground truth on the built-in scenes, docs/tuning.md)
    odometry_cov_scale: float = 8.0
    #: the scale of the increment covariance's translation part (x, y rows and columns; None:
    #: ``odometry_cov_scale`` for all three). The heading part keeps ``odometry_cov_scale``:
    #: the yaw-rate bias argument above is about heading; along a corridor the registration is
    #: weakest and the EKF's wheel + radar speed strongest (docs/tuning.md "Branch slamfam")
    odometry_translation_cov_scale: float | None = Field(None, gt=0.0)
    #: same for registration factors (accumulated points are not independent, so the alignment's
    #: covariance is optimistic; docs/tuning.md)
    registration_cov_scale: float = 1.5
    #: same for loop-closure factors (the verification's alignment covariance plus its
    #: look-alikes' spread): a laser scan's points are not independent either, and its
    #: closures came out ~10x overconfident against the logs' reference poses (docs/tuning.md)
    loop_cov_scale: float = Field(1.0, gt=0.0)
    #: a registration factor joins keyframe k to the accepted registration this many keyframes
    #: back (1: the previous keyframe; see pipeline._registration_anchor), unless the two
    #: headings differ by more than the rotation limit (a turn: the previous keyframe): scan-to-map
    #: errors are each alignment's jitter, not a random walk (docs/tuning.md)
    registration_anchor_keyframes: int = Field(5, ge=1)
    registration_anchor_max_rotation_deg: float = Field(30.0, gt=0.0)
    #: the poses at which the keyframe scans sit in the registration's local map: "registration"
    #: (each scan where its own registration put it, kiss-icp's way: the registration chain then
    #: drifts like an odometry) or "graph" (after each iSAM2
    #: update, the local map rebuilt from the graph's estimate of the keyframes in range;
    #: docs/tuning.md "Branch drift6"); laser keeps "registration" (not measured there)
    registration_map: Literal["registration", "graph"] = "graph"
    #: with ``registration_map: graph``, the rebuilt map holds at most this many keyframes (the
    #: latest of those in range): on a building revisited lap after lap every keyframe stays in
    #: range, and a rebuild from all of them costs in proportion to the whole run (quadratic
    #: over it). 200 is more than the built-in loop's 168 keyframes, which are all in range.
    registration_map_keyframes: int = Field(200, ge=1)
    #: the yaw-rate bias left in the EKF increments, learnt from the accepted registrations
    #: (radarslam.backend.yaw_bias) and removed from each new odometry factor: prior sigma,
    #: random walk, gate (sigmas)
    yaw_bias: bool = True
    yaw_bias_prior_degps: float = 0.3
    yaw_bias_random_walk_degps_per_sqrt_s: float = 0.01
    yaw_bias_gate_sigmas: float = 4.0

    @property
    def loop_gate_chi2(self) -> float:
        """``loop_gate_probability`` as a chi-square(3) bound on the Mahalanobis distance squared."""
        return _chi2_3dof(self.loop_gate_probability)


class LoopClosureConfig(_Section):
    enabled: bool = True
    #: candidates from the current estimate
    distance_gate_m: float = 3.0
    min_time_gap_s: float = 20.0
    max_candidates: int = 3
    #: place descriptor (polar occupancy of the local submap)
    descriptor: bool = True
    descriptor_rings: int = 20
    descriptor_sectors: int = 60
    descriptor_max_range_m: float = 12.0
    descriptor_max_distance: float = 0.25
    #: a descriptor match may be at most max(distance_gate_m, drift_per_m x path since) away
    drift_per_m: float = 0.1
    #: a verified closure may correct the heading by at most max(min_yaw_drift_deg,
    #: yaw_drift_deg_per_m x path since) and the position by the distance rule above
    min_yaw_drift_deg: float = 15.0
    yaw_drift_deg_per_m: float = 0.5
    submap_keyframes: int = 3
    #: verification: kiss-icp registration of the two submaps, coarse then fine
    coarse_distance_m: float = 2.0
    fine_distance_m: float = 0.5
    #: multi-start grid around the guess (m): half-width and step
    search_radius_m: float = 1.0
    search_step_m: float = 1.0
    #: the grid's half-width is the smaller of search_radius_m and this many sigmas of the
    #: graph's relative-pose uncertainty (its largest position axis): where the prior pins the
    #: place to well inside one grid step, one start suffices (0: always the full grid; on
    #: the radar loops the graph's covariance understates the guess's error, so radar keeps it)
    search_sigmas: float = Field(0.0, ge=0.0)
    #: verifications per keyframe at most (the nearest candidates first; 0: every candidate)
    max_verifications: int = Field(0, ge=0)
    #: solutions scored on the overlap (source points in the target's occupied cells of this
    #: size, dilated by this many cells): the share within overlap_inlier_m (one map voxel,
    #: docs/tuning.md); those
    #: within ambiguity_margin, or ambiguity_z binomial sigmas, of the best are look-alikes that
    #: spread the covariance; overlaps below min_overlap_ratio of the largest are dropped
    overlap_cell_m: float = 1.0
    overlap_dilate_cells: int = 1
    overlap_inlier_m: float = 0.15
    ambiguity_margin: float = 0.03
    ambiguity_z: float = 2.0
    min_overlap_ratio: float = 0.5
    #: look-alikes farther from the guess than this (Mahalanobis, the graph's relative-pose
    #: covariance, chi-square(3) units: a distance squared, not an acceptance gate) are other
    #: places, left out of the spread (docs/tuning.md)
    lookalike_gate_chi2: float = 40.0
    #: a closure whose loose direction exceeds max_sigma_m gets this sigma along it (0: keep)
    ambiguous_sigma_m: float = 5.0
    #: closures only between views at most this far apart in heading (candidates and result)
    max_heading_difference_deg: float = 45.0
    #: also between views facing each other (a corridor driven there and back): an older
    #: keyframe whose heading is within ``max_heading_difference_deg`` of the opposite one and
    #: whose view centre (``view_ahead_m`` ahead of it) lies within ``distance_gate_m`` of this
    #: keyframe's; the two submaps then see the same stretch from its two ends
    opposite_views: bool = True
    view_ahead_m: float = Field(4.0, ge=0.0)
    #: such a closure's covariance times this (the two views' walls disagree by more than one
    #: registration's noise: on the train seeds their error^2 / variance came out 4-5 on average
    #: across and in heading, docs/tuning.md "Lead, session 16")
    opposite_cov_scale: float = Field(4.0, gt=0.0)
    min_fitness: float = 0.6
    #: a start whose ICP pose (before the refinement) holds fewer than this share of the
    #: source points within ``inlier_distance_m`` is dropped there, without the refinement and
    #: the covariance (0: off): the refinement moves fitness by a few points, so a start far
    #: below ``min_fitness`` after ICP ends below it (docs/tuning.md "Branch speed6")
    icp_min_fitness: float = Field(0.0, ge=0.0, le=1.0)
    min_inliers: int = 40
    inlier_distance_m: float = 0.25
    #: accept: the tightest translation direction and the heading pinned to these sigmas
    max_sigma_m: float = 0.3
    max_sigma_yaw_deg: float = 1.0
    #: probability of the 3-dof Mahalanobis gate of the closure's correction against the graph's
    #: marginals
    gate_probability: float = Field(0.999, gt=0.0, lt=1.0)
    #: a closure that passes every check but that gate is kept aside and handed to the final
    #: batch (its loop-free consistency gate and GNC decide), not dropped: one slightly wrong
    #: closure accepted earlier makes the graph confident enough to gate the true ones out
    defer_gated: bool = True
    #: a closure must not touch keyframes closer than this (in keyframe count) to the last one
    min_keyframe_gap: int = 10
    #: which verified closures of one keyframe enter the graph: information (the most
    #: informative one), fitness (the best overlap) or all
    select: Literal["information", "fitness", "all"] = "information"
    #: after an accepted closure, skip the search for this many keyframes (bounds the cost)
    cooldown_keyframes: int = 1
    #: the estimate used for candidate gating: this many of its rows re-read from iSAM2 a
    #: keyframe (round robin, one pose each; the candidates' own rows are re-read before
    #: verification), and the keyframe index rebuilt every this many keyframes
    refresh_keyframes: int = Field(10, ge=1)

    @property
    def gate_chi2(self) -> float:
        """``gate_probability`` as a chi-square(3) bound on the Mahalanobis distance squared."""
        return _chi2_3dof(self.gate_probability)


class RefineConfig(_Section):
    """Map refinement after the final batch (radarslam.backend.refine): each keyframe scan
    re-registered to the map of all keyframes at their optimised poses, the poses re-solved."""

    enabled: bool = False
    #: passes of alignment and re-solve (each starts from the previous pass's poses)
    iterations: int = Field(3, ge=1)
    #: the alignments' covariance (their Hessian's, as the registration computes it) times this
    map_cov_scale: float = Field(1.0, gt=0.0)
    #: the odometry factors' covariance (as in the graph) times this: an alignment against the
    #: whole map pins a keyframe far better than the wheels relate it to its neighbour; the
    #: odometry only carries keyframes whose alignment fails (docs/tuning.md, helper laser5)
    odometry_cov_scale: float = Field(100.0, gt=0.0)


class MapConfig(_Section):
    voxel_size_m: float = 0.05
    #: a point is kept when another keyframe saw a point within this radius
    consistency_radius_m: float = 0.15
    min_keyframes: int = 2
    #: cluster the points on no wall into objects (DBSCAN, radarslam.backend.objects)
    cluster: bool = True
    cluster_eps_m: float = 0.3
    cluster_min_points: int = 10


class OccupancyConfig(_Section):
    """The occupancy grid (radarslam.backend.occupancy): inverse sensor model and its clamps."""

    resolution_m: float = Field(0.05, gt=0.0)
    #: probability a cell in a hit's footprint is occupied, and one a ray crossed
    p_hit: float = Field(0.7, gt=0.5, lt=1.0)
    p_miss: float = Field(0.35, gt=0.0, lt=0.5)
    #: log-odds clamps, as probabilities (OctoMap's 0.12 / 0.97): a cell stays able to change
    p_clamp_min: float = Field(0.12, gt=0.0, lt=0.5)
    p_clamp_max: float = Field(0.97, gt=0.5, lt=1.0)
    #: a cell is occupied above, free below these probabilities (else unknown)
    occupied_probability: float = Field(0.65, gt=0.5, lt=1.0)
    free_probability: float = Field(0.25, gt=0.0, lt=0.5)
    #: a hit's angular footprint as a fraction of the mode's -3 dB beam width (7.3 deg long,
    #: 14.5 deg short): a detection's azimuth is estimated far inside its beam, and a full-beam
    #: arc at grazing incidence stands across the wall (docs/occupancy.md measures it)
    hit_width_beams: float = Field(0.1, gt=0.0)
    #: beam of laser scans and of any point mode the log's radar config does not describe
    laser_beam_width_deg: float = Field(0.5, gt=0.0)
    laser_range_resolution_m: float = Field(0.05, gt=0.0)
    #: grid border around the points and sensor positions (m); cell budget (coarser cells beyond)
    margin_m: float = Field(1.0, ge=0.0)
    max_cells: int = Field(4_000_000, ge=1)


class GhostConfig(_Section):
    """Ghost and clutter removal from the map (radarslam.backend.ghosts), on the occupancy grid
    of the consistency-filtered points."""

    enabled: bool = True
    #: a cell above this occupancy probability blocks the rays that cross it
    blocking_probability: float = Field(0.8, gt=0.5, lt=1.0)
    #: a point this close behind the last blocking cell on its ray is kept: the wall's own band of
    #: hits (range resolution, pose error, the keyframe's travel) is this thick (m)
    behind_margin_m: float = Field(0.3, ge=0.0)
    #: the surface through a blocking cell: the principal axes of the map points this close to it
    #: (m); a line when the minor axis variance is below ``line_eigen_ratio`` x the major one
    surface_radius_m: float = Field(0.6, gt=0.0)
    line_eigen_ratio: float = Field(0.1, gt=0.0, le=1.0)
    #: a point whose own cell is below this occupancy probability lies in space other keyframes
    #: carved free (only effective above occupancy.p_clamp_min, the lowest a cell can reach)
    free_probability: float = Field(0.125, gt=0.0, lt=0.5)
    #: walls fitted to the points (RANSAC lines cut at gaps): a point this close to a line is on
    #: it (half the band of hits a wall leaves, m)
    wall_inlier_m: float = Field(0.15, gt=0.0)
    #: the band of hits a wall leaves (range resolution, pose error): the points this close to a
    #: fitted line belong to it and seed no other line (m)
    wall_band_m: float = Field(0.4, gt=0.0)
    #: a wall needs this many points over this length (m), with no gap longer than wall_gap_m
    wall_min_points: int = Field(30, ge=3)
    wall_min_length_m: float = Field(2.0, gt=0.0)
    wall_gap_m: float = Field(0.5, gt=0.0)
    #: share of a wall's length (in 0.25 m bins) that must hold points
    wall_min_coverage: float = Field(0.7, ge=0.0, le=1.0)
    #: line hypotheses join a point to a neighbour within this radius (m)
    wall_pair_radius_m: float = Field(1.0, gt=0.0)
    #: a point behind a wall is a ghost when its mirror image across the wall has this many map
    #: points within this radius (m): the real reflector of a first-order multipath image
    mirror_radius_m: float = Field(0.2, gt=0.0)
    mirror_min_points: int = Field(5, ge=1)
    #: ... and at least this many times the map points within mirror_radius_m of the point
    #: itself: an image is sparser than its reflector (0: no such test; off because at 0.5 the
    #: side-room walls it keeps tilt the corridor's wall slope with the trajectory's heading,
    #: docs/tuning.md "Branch map5")
    mirror_density_ratio: float = Field(0.0, ge=0.0)
    #: a point this far beyond a wall on its ray is a ghost with or without a reflector in the map
    #: (the object a ghost mirrors may lie behind the radar, outside every scan) (m)
    deep_behind_m: float = Field(3.0, gt=0.0)
    #: map points this close to a wall, or to a wall parallel to it, are its band of hits, no
    #: reflector of a mirror image across it (m): wider than wall_inlier_m, since a wall's hits
    #: smear in azimuth and a fitted line sits in front of a wall with objects against it (at
    #: 0.15 m a side room seen through glass was the "image" of the far corridor wall's band;
    #: docs/tuning.md "Branch map10")
    reflector_band_m: float = Field(0.25, gt=0.0)
    #: a fitted wall blocks: at most this share of the points on it or hidden behind it
    #: (beyond behind_margin_m on rays that cross it) are hidden; else it is no wall (desks, clutter)
    wall_see_through_share: float = Field(0.3, gt=0.0, le=1.0)
    #: the behind-wall test extends each fitted wall by this at both ends (m): a wall's run of
    #: hits ends where something in front of it hides the rest (a desk against the end wall)
    wall_extend_m: float = Field(1.0, ge=0.0)
    #: ... except where a ray crosses that extension in a cell of the occupancy grid whose
    #: probability is below this: the keyframes' rays went through there, so it is an opening
    #: (a doorway beside the wall's end), not a hidden stretch of the wall (0: off)
    wall_extend_free_probability: float = Field(0.0, ge=0.0, lt=0.5)
    #: a point within wall_inlier_m of a fitted wall is never removed as behind another wall
    behind_spares_walls: bool = True
    #: ... unless more than this share of that wall's points are mirror images across another
    #: wall: the wall is then an image itself and spares nothing (1.0: every wall spares)
    mirror_wall_share: float = Field(0.5, ge=0.0, le=1.0)
    #: a point seen through a stretch of fitted wall (bins of opaque_bin_m along it) that hides
    #: at most wall_see_through_share of its points is behind it, reflector or not
    behind_opaque: bool = True
    opaque_bin_m: float = Field(0.5, gt=0.0)
    #: ... except where the ray crosses the wall this close to one of its ends (m)
    opaque_end_m: float = Field(0.5, ge=0.0)
    #: also the cell-neighbourhood surface test (normals of the grid's blocking cells)
    surface_test: bool = False


class ScanFilterConfig(_Section):
    """Before registration, each new keyframe scan loses its points in space that older
    keyframes' rays carved free, except near walls fitted to their points (``ghosts``' wall
    fit and ``wall_band_m``; radarslam.backend.scan_filter): detections that move with the
    sensor tip the scan-to-map heading (docs/tuning.md "Branch walls8")."""

    enabled: bool = False
    #: the free space comes from this many keyframes before the new one, at their map poses
    keyframes: int = Field(20, ge=1)
    #: cell of that grid (m); the grid's inverse sensor model is ``occupancy``'s otherwise
    resolution_m: float = Field(0.1, gt=0.0)
    #: a cell below this occupancy probability is free (above occupancy.p_clamp_min to act)
    free_probability: float = Field(0.13, gt=0.0, lt=0.5)


class PipelineConfig(_Section):
    frontend: FrontendSection = Field(default_factory=FrontendSection)
    ekf: EkfConfig = Field(default_factory=EkfConfig)
    keyframes: KeyframeConfig = Field(default_factory=KeyframeConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    graph: GraphConfig = Field(default_factory=GraphConfig)
    loop_closure: LoopClosureConfig = Field(default_factory=LoopClosureConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    map: MapConfig = Field(default_factory=MapConfig)
    occupancy: OccupancyConfig = Field(default_factory=OccupancyConfig)
    ghosts: GhostConfig = Field(default_factory=GhostConfig)
    scan_filter: ScanFilterConfig = Field(default_factory=ScanFilterConfig)
    #: write kiss-icp's own pipeline on the same scans as the radar-only peer
    kiss_icp_peer: bool = True
    #: the peer in a worker process beside the run (nothing waits for it until the end; on a
    #: machine with a free core it costs no time), else in this process; the same poses
    kiss_icp_peer_worker: bool = True
    #: the occupancy grid, map.pgm, map.yaml and map.png made in a worker process (started with
    #: the run, it imports matplotlib meanwhile) while the other outputs are written; the same files
    output_worker: bool = True
    #: on a laser log, reading, the EKF and keyframe selection in a worker process ahead of the
    #: back-end (backend/front_half.py); the same keyframes, increments and trajectories
    front_worker: bool = True
    #: per sensor (the log's ``sensor``: "radar", "laser"), overrides of these defaults applied
    #: under the user's own settings when a run opens its log (:func:`for_sensor`)
    sensor_defaults: dict[str, dict[str, Any]] = Field(default_factory=lambda: _copy(SENSOR_DEFAULTS))
    #: the sensor whose defaults were applied (None: not resolved yet); set by :func:`for_sensor`
    sensor: str | None = None


#: a laser scan (180-360 beams, centimetre noise) covers the scene alone, and dense logs hold a
#: scan every few centimetres: one scan per keyframe, keyframes by motion, one ICP start in
#: registration and in loop verification (a laser scan pins its pose where a radar scan leaves
#: a hallway's length loose), at most 3 verifications a keyframe, a coarser EKF step (wheel
#: inputs are constant between samples) that holds each sample forward from its time (the
#: CARMEN reader's samples are forward holds of the logged poses, ``ekf.sample_lead_fraction``
#: 0; a radar log's are instantaneous twists), the closures' and the odometry's covariances scaled to
#: what the logs' reference poses show, the map refinement after the batch (a laser scan
#: alone pins a keyframe against the whole map), loop verification stopped after ICP for a
#: start far from overlapping, no ghost removal (a laser has no multipath: what it sees
#: behind a wall it saw through a door), no closures between facing views (the radar's are
#: for a forward-looking sensor's there-and-back; a laser sees all around) and no object
#: clustering (DBSCAN at 0.3 m chains a laser map's dense points into wall-sized blobs, no
#: objects); docs/tuning.md "Dense laser logs (issue 18)",
#: "helper graph4", "helper laser5" and "Branch speed6" measure each
SENSOR_DEFAULTS: dict[str, dict[str, Any]] = {
    "laser": {
        "keyframes": {"accumulate": False, "distance_m": 1.0, "rotation_deg": 15.0, "time_s": 60.0},
        "ekf": {"max_step_s": 0.25, "sample_lead_fraction": 0.0},
        "graph": {"loop_cov_scale": 9.0, "odometry_cov_scale": 32.0, "registration_map": "registration"},
        "registration": {"multistart_radius_m": 0.0},
        "loop_closure": {
            "search_radius_m": 0.0,
            "max_verifications": 3,
            "icp_min_fitness": 0.45,
            "cooldown_keyframes": 1,
            "submap_keyframes": 1,
            "opposite_views": False,
        },
        "refine": {"enabled": True},
        "ghosts": {"enabled": False},
        "map": {"cluster": False},
    },
}


def _copy(d: dict) -> dict:
    return {k: _copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def for_sensor(config: PipelineConfig, sensor: str) -> PipelineConfig:
    """``config`` with ``config.sensor_defaults[sensor]`` under the keys the user set (a key set
    in a file or by --set wins); idempotent, and ``sensor`` recorded in the result."""
    if config.sensor == sensor:
        return config
    user = config.model_dump(exclude_unset=True)
    data = _merge(config.sensor_defaults.get(sensor, {}), user)
    data["sensor"] = sensor
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise RadarSlamError(f"sensor_defaults.{sensor}: {errs}") from None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    """Defaults, then the YAML file's keys, then ``overrides`` (nested dicts).

    Raises:
        RadarSlamError: unreadable YAML or invalid / unknown keys (named).
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            loaded = load_yaml(p.read_text())
        except FileNotFoundError:
            raise RadarSlamError(f"{p}: no such config file") from None
        except yaml.YAMLError as exc:
            raise RadarSlamError(f"{p}: invalid YAML: {exc}") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise RadarSlamError(f"{p}: top level must be a mapping")
        data = loaded or {}
    if overrides:
        data = _merge(data, overrides)
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise RadarSlamError(f"{path or 'config'}: {errs}") from None
