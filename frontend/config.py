"""Configuration of the FMCW front-end (pydantic v2, partial YAML overrides, unknown keys rejected).

The back-end composes :class:`FrontendConfig` into its pipeline configuration as the ``frontend:``
section; every sub-section can be given partially, e.g. ``{"cfar": {"pfa": 1e-4}}``.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RangeDopplerConfig(_Section):
    """Windows of the 2D FFT and the processed range span."""

    range_window: Literal["hann", "hamming", "blackman", "rect"] = "hann"
    doppler_window: Literal["hann", "hamming", "blackman", "rect"] = "hann"
    #: ranges below this are leakage of the transmitter and the DC bin, never reported
    min_range_m: float = Field(0.25, ge=0.0)
    #: sub-bin refinement of range and Doppler (Gaussian fit on the log power of 3 bins)
    refine: bool = True
    #: Doppler refined per target on its own beam (not on the channel-summed power, which mixes
    #: the reflectors of other azimuths in the same range bin into the profile)
    doppler_per_target: bool = True
    #: remove the expected noise power from the per-target Doppler profile before interpolating
    doppler_noise_subtraction: bool = True
    #: that beam also nulls the strongest source in the profile's cells that the angle
    #: estimator did not report. Off by default: it reduces the lateral-speed bias of a turn in
    #: place but raises the straight-driving v_y bias, which the lever arm turns into a yaw-rate
    #: error over long straight runs (docs/tuning.md)
    doppler_unresolved_null: bool = False


class PlateauSplitConfig(_Section):
    """Two targets one to three bins apart in range or Doppler (:mod:`radarslam.frontend.plateau`):
    a fit of the window's kernel to the complex cells, one target vs two."""

    #: "rect_window": when the range or the Doppler window is rectangular (default); "always";
    #: "never". Not by default with the Hann window, whose main lobe already separates such
    #: pairs less often than the split mistakes noise for a second target, at about the cost of
    #: the CFAR itself; a rectangular window needs it for its one-bin resolution (docs/tuning.md)
    when: Literal["rect_window", "always", "never"] = "rect_window"
    #: false-alarm probability of each chi-square test (one-target residual, two-vs-one ratio)
    pfa: float = Field(1e-4, gt=0.0, lt=0.5)
    #: the two-target model must also explain this share of the cells' energy more than one
    #: target (the separable kernel misses a little of a single target: range migration)
    model_error: float = Field(0.01, ge=0.0, lt=1.0)
    #: closest pair of offsets the two-target search tries (bins)
    min_separation_bins: float = Field(0.5, gt=0.0, le=2.0)
    #: offset grid of the search (bins)
    grid_step: float = Field(0.1, gt=0.0, le=0.25)


class CfarConfig(_Section):
    """CFAR on the channel-summed power map (Gamma(M)-distributed noise).

    Three training windows around the cell under test: leading and lagging along range
    (``train_range`` cells beyond ``guard_range``), and along Doppler on both sides, cyclic
    (``train_doppler`` cells beyond ``guard_doppler`` on each side). The noise estimate is the
    smallest of the three (smallest-of along range; the Doppler window keeps a stationary ridge,
    e.g. a wall seen along its length, from masking itself along range). ``ca``: each window's
    mean; ``os``: each window's ordered statistic of rank ``os_rank`` (a fraction).
    """

    kind: Literal["ca", "os"] = "ca"
    guard_range: int = Field(2, ge=0)
    train_range: int = Field(8, ge=1)
    guard_doppler: int = Field(2, ge=0)
    train_doppler: int = Field(6, ge=1)
    pfa: float = Field(1e-6, gt=0.0, lt=0.5)
    os_rank: float = Field(0.75, gt=0.0, lt=1.0)
    #: peaks weaker than the strongest peak within ``sidelobe_span`` bins (same Doppler row
    #: or same range column) by more than this are window sidelobes (Hann: -31.5 dB)
    sidelobe_rejection_db: float = Field(27.0, ge=0.0)
    sidelobe_span: int = Field(6, ge=0)
    #: also below the window's own sidelobe envelope (worst case over the target's offset in its
    #: cell) plus this margin, within the lags where that envelope exceeds the floor above
    #: (the rectangular window's sinc tails: -9.5 dB at two bins, -27 dB only at twelve)
    sidelobe_margin_db: float = Field(3.0, ge=0.0)
    #: Doppler bins beyond this radial velocity are not searched (the robot drives <= 8 m/s and
    #: people walk <= 3 m/s; the short mode spans +-40 m/s). None searches every bin.
    max_radial_velocity_mps: float | None = Field(12.0, gt=0.0)
    #: a detection whose range or Doppler neighbour is also above the threshold may be two
    #: targets one bin apart (the 3x3 grouping keeps one cell of such a plateau)
    plateau_split: PlateauSplitConfig = PlateauSplitConfig()


class InterpolationConfig(_Section):
    """Friedlander least-squares transform of the real (sparse) array to a filled uniform one."""

    #: sector width (deg); one matrix per sector, the sector picked by a coarse Bartlett scan
    sector_width_deg: float = Field(20.0, gt=0.0, le=180.0)
    #: each sector's matrix is fitted over the sector widened by this on both sides (deg)
    sector_margin_deg: float = Field(3.0, ge=0.0)
    #: Tikhonov term relative to the mean eigenvalue of A_real A_real^H (bounds noise gain)
    regularisation: float = Field(1e-3, ge=0.0)
    design_step_deg: float = Field(0.25, gt=0.0)


class AngleConfig(_Section):
    """Angle estimation on one range-Doppler cell (single snapshot)."""

    method: Literal["bartlett", "capon", "music"] = "bartlett"
    grid_step_deg: float = Field(0.5, gt=0.0, le=5.0)
    coarse_step_deg: float = Field(1.0, gt=0.0, le=5.0)
    #: a second spectrum peak within this many dB of the strongest one is a second target
    second_peak_db: float = Field(6.0, ge=0.0)
    max_targets_per_cell: int = Field(2, ge=1, le=4)
    #: a cell splits into several targets only above this SNR (noise cells show random peaks)
    second_target_min_snr_db: float = Field(9.0, ge=0.0)
    #: refine a single peak with the exact real-array Bartlett (no interpolation bias)
    refine_on_real_array: bool = True
    #: targets whose real-array spectrum peaks beyond FOV + this margin are dropped
    fov_margin_deg: float = Field(2.0, ge=0.0)
    #: a single-target cell better explained by a source pair with one outside the FOV keeps
    #: only the in-FOV source (or no point): out-of-FOV wall pairs otherwise alias inside it
    outside_fov_pairs: bool = True
    #: a cell whose targets leave more residual than noise is searched for the best pair of
    #: sources inside the FOV (two walls at one range and Doppler)
    pair_search: bool = True
    #: the weaker source of a searched pair may be this much weaker (its power must also be
    #: 4 noise powers or more: significance, not the spectrum's peak ratio, decides)
    pair_search_max_rel_db: float = Field(15.0, ge=0.0)
    capon_loading: float = Field(1e-2, gt=0.0)
    #: sub-array length of forward-backward spatial smoothing (fraction of the uniform array)
    smoothing_fraction: float = Field(0.6, gt=0.2, le=1.0)


class FusionConfig(_Section):
    """Superposition of the short-mode scan on the long-mode one."""

    range_tol_m: float = Field(0.10, gt=0.0)
    azimuth_tol_deg: float = Field(3.0, gt=0.0)
    velocity_tol_bins: float = Field(1.0, gt=0.0)
    compensate_burst_offset: bool = True


class EgoVelocityConfig(_Section):
    """RANSAC + least squares on v_r = -v . u."""

    ransac_iterations: int = Field(100, ge=1)
    #: inlier gate in standard deviations of the per-point residual model
    n_sigma: float = Field(3.0, gt=0.0)
    #: per-point radial-velocity sigma, in velocity-resolution units, for points with a known
    #: SNR: sqrt(floor^2 + snr_factor^2 / snr); ``velocity_sigma_factor`` when the SNR is NaN
    velocity_sigma_floor: float = Field(0.02, gt=0.0)
    velocity_sigma_snr_factor: float = Field(0.4, ge=0.0)
    velocity_sigma_factor: float = Field(0.15, gt=0.0)
    #: iteratively reweighted steps with Tukey's biweight on the gated residuals (0: plain
    #: weighted least squares on the inliers)
    robust_iterations: int = Field(3, ge=0)
    #: the biweight's scale in sigmas (4.685: 95 % efficiency on Gaussian residuals)
    biweight_c: float = Field(4.685, gt=0.0)
    min_inliers: int = Field(6, ge=2)
    min_inlier_share: float = Field(0.3, ge=0.0, le=1.0)
    #: reject the fit when cond(A^T A) of the inlier directions exceeds this
    max_condition: float = Field(1e4, gt=1.0)
    #: hypotheses farther than this from the hint (m/s) are not considered
    hint_gate_mps: float = Field(0.5, gt=0.0)
    #: a point within this distance (m) of a clearly moving point, whose radial velocity fits
    #: that neighbour's motion better than the static world, is moving too (an extended mover
    #: such as a person; 0 disables)
    mover_neighbourhood_m: float = Field(0.5, ge=0.0)
    #: temporal cue (``MoverMemory``; only when ``process`` gets the frame time): a point the
    #: Doppler calls static is moving when clear movers were within ``mover_memory_radius_m`` of
    #: it in the last ``mover_memory_s`` seconds and its Doppler fits their motion (a person
    #: crossing straight ahead has the Doppler of the static world there). 0 disables.
    mover_memory_s: float = Field(0.3, ge=0.0)
    mover_memory_radius_m: float = Field(0.3, gt=0.0)
    #: a remembered mover is clear (may re-label) when its residual exceeds this many inlier gates
    mover_seed_gates: float = Field(2.0, ge=1.0)
    seed: int = 0


class FrontendConfig(_Section):
    """All front-end sections; ``FrontendConfig.from_dict({...})`` accepts partial sections."""

    range_doppler: RangeDopplerConfig = RangeDopplerConfig()
    cfar: CfarConfig = CfarConfig()
    interpolation: InterpolationConfig = InterpolationConfig()
    angle: AngleConfig = AngleConfig()
    fusion: FusionConfig = FusionConfig()
    ego_velocity: EgoVelocityConfig = EgoVelocityConfig()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> "FrontendConfig":
        return cls.model_validate(dict(data or {}))

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> "FrontendConfig":
        """Deep-merge partial overrides (unknown keys raise pydantic's ValidationError)."""
        base = self.model_dump()
        for key, value in (overrides or {}).items():
            if isinstance(value, Mapping) and isinstance(base.get(key), dict):
                base[key] = {**base[key], **value}
            else:
                base[key] = value
        return type(self).model_validate(base)
