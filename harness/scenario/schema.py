"""The scenario schema: one section class per part of the world, the flight
software and the experiment, and :class:`Spec`, the whole scenario's typed
model.  Each field's unit is in its name and its allowed range in its
declaration; ``harness reference`` prints them (docs/scenario-reference.md)."""
from __future__ import annotations

import math
import warnings
from typing import Annotated, Any, Literal

import annotated_types as at

from pydantic import Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from estimators.variants import VARIANTS
from harness.scenario.fields import F, SONAR_MOUNT_OFFSET_M, CrossFieldError, Section, Vec2, Vec3
from harness.world import textures


class Sim(Section):
    physics_hz: int = Field(500, ge=100, le=2000, description="physics (and IMU) rate [Hz]")
    duration_s: float = F(30.0, gt=0, hi=600, unit="s", doc="flight length")


class Excitation(Section):
    """An identification input added to the loops (``harness tune`` flies it;
    off by default).  Each amplitude is in its loop's command units."""
    signal: Literal["none", "step", "doublet", "chirp"] = Field("none", description="none, step, doublet (+1 then -1), or linear chirp")
    start_s: float = F(0.0, 0, 600, unit="s", doc="start of the excitation window")
    duration_s: float = F(10.0, gt=0, hi=600, unit="s", doc="its length")
    f0_hz: float = F(0.1, gt=0, hi=100, unit="Hz", doc="chirp start frequency")
    f1_hz: float = F(3.0, gt=0, hi=100, unit="Hz", doc="chirp end frequency")
    altitude_mps2: float = F(0.0, 0, 20, unit="m/s^2", doc="added to the altitude loop's vertical acceleration command")
    horizontal_mps2: float = F(0.0, 0, 20, unit="m/s^2", doc="added to the horizontal loop's acceleration command, world x and y")
    attitude_deg: float = F(0.0, 0, 30, unit="deg", doc="added to the roll and pitch setpoints")


class Failsafe(Section):
    """What the autopilot does when its horizontal estimate has gone unaided: no flow frame (no
    velocity measurement for the oracle) updated it for ``flow_loss_s``, counted once one has in
    the air (a position had and lost, in the climb too) or from the hold's start (one never had;
    ``count_from = "gate"``: from entering the flow's altitude gate in the climb).
    The flow chain counts a frame inside the altitude gate with quality at or above
    gains.flow.quality_min; the EKF a flow update it fused.  ``none`` flies on (the estimate
    dead-reckons until the vehicle is 10 m away: a flyaway); ``level`` holds the height with zero
    tilt setpoints (PX4's altitude mode with centred sticks, COM_POSCTL_NAVL = 0) and drifts with
    the air; ``land`` descends at ``land_rate_mps`` from the height it had, levelled, and disarms
    on touchdown (PX4's Land/Descend, COM_POSCTL_NAVL = 1; ArduPilot's EKF failsafe,
    FS_EKF_ACTION = 1).  The default is ``land``: the simulated vehicle has no pilot to take
    over, and an unattended autopilot that has lost its position lands."""
    mode: Literal["none", "level", "land"] = Field("land", description="none, level (altitude hold, zero tilt), land")
    flow_loss_s: float = F(1.0, gt=0, hi=600, unit="s",
                           doc="unaided time that triggers it (PX4's COM_POS_FS_DELAY: 1 s)")
    land_rate_mps: float = F(0.7, gt=0.05, hi=3, unit="m/s", doc="descent rate (PX4's MPC_LAND_SPEED: 0.7 m/s)")
    count_from: Literal["hold", "gate"] = Field(
        "hold", description="where a position never had starts counting as lost: at the hold's start (hold), or "
                            "on entering the flow's altitude gate in the climb (gate: a take-off into wind whose flow "
                            "is never taken, as past its ceiling with a flow guard, lands instead of flying away)")


class Flight(Section):
    altitude_setpoint_m: float = F(1.0, gt=0, hi=10, unit="m", doc="hover height of the CG above ground")
    takeoff_at_s: float = F(1.0, 0, 60, unit="s", doc="time on the ground (filters settle) before the climb")
    climb_rate_mps: float = F(0.5, gt=0, hi=3, unit="m/s", doc="setpoint ramp rate of the climb")
    hold_start_s: float = F(8.0, 0, 600, unit="s", doc="start of the hold phase (metrics window)")
    initial_yaw_deg: float = F(0.0, -180, 180, unit="deg", doc="heading at rest, held in flight")
    excitation: Excitation = Excitation()
    failsafe: Failsafe = Failsafe()


class Vehicle(Section):
    # None: the MJCF's value (harness/world/assets/quadrotor.xml, with its sources).
    # The controller always assumes the MJCF airframe.
    mass_kg: float | None = F(None, gt=0.2, hi=10, unit="kg", doc="airframe mass (MJCF: 1.4)")
    inertia_kgm2: Vec3 | None = Field(None, description="principal inertia, body FLU (MJCF: 0.0211, 0.0219, 0.0366) [kg m^2]")
    motor_tau_s: float | None = F(None, gt=0.001, hi=0.5, unit="s", doc="first-order thrust lag (MJCF: 0.02)")
    thrust_max_n: float | None = F(None, gt=0.5, hi=100, unit="N", doc="per-rotor thrust limit (MJCF: 11.2)")
    thrust_coeff: float = F(1.105e-5, gt=0, hi=1e-3, unit="N/(rad/s)^2", doc="c_T, thrust = c_T w^2")
    body_drag_coeff: float = F(0.055, 0, 5, unit="N/(m/s)^2", doc="airframe drag, F = -C |v| v (air-relative)")
    rotor_drag_coeff: float = F(8.06428e-5, 0, 1e-2, unit="N s/m per rad/s", doc="linear rotor drag per rotor, F = -k w v_perp")
    ground_effect: bool = Field(True, description="Cheeseman-Bennett thrust gain near the ground")
    rotor_radius_m: float = F(0.127, gt=0.01, hi=1.0, unit="m", doc="propeller radius (10 in prop)")
    # What a fixed throttle meets (estimator.variant = flow_only_fixed_throttle); an altitude loop absorbs
    # both.  No datasheet gives them for this airframe: 0 is a perfect trim and a full battery's plateau.
    thrust_spread: float = F(0.0, 0, 0.5, doc="1-sigma relative spread across rollouts of the thrust delivered per command")
    thrust_sag_per_s: float = F(0.0, 0, 0.01, unit="1/s", doc="relative thrust lost per second at a fixed command (battery sag)")

    @model_validator(mode="after")
    def _positive_inertia(self):
        if self.inertia_kgm2 is not None and any(not (0 < v <= 10) or not math.isfinite(v) for v in self.inertia_kgm2):
            raise CrossFieldError("inertia_kgm2", "each value must be in (0, 10] kg m^2")
        return self


class Pulse(Section):
    start_s: float = F(..., 0, 600, unit="s")
    duration_s: float = F(..., gt=0, hi=600, unit="s")
    force_n: Vec3 = Field([0.0, 0.0, 0.0], description="world ENU [N]")
    torque_nm: Vec3 = Field([0.0, 0.0, 0.0], description="body FLU [N m]")


class Wind(Section):
    mean_speed_mps: float = F(0.0, 0, 30, unit="m/s", doc="mean wind speed")
    direction_deg: float = F(0.0, -360, 360, unit="deg", doc="direction the air moves toward, CCW from +x (east)")
    turbulence: Literal["dryden", "none"] = Field("dryden", description="MIL-F-8785C low-altitude Dryden turbulence")
    w20_mps: float | None = F(None, 0, 30, unit="m/s", doc="wind at 20 ft setting the turbulence intensity (default: mean speed)")


class Disturbance(Section):
    pulses: list[Pulse] = Field(default_factory=list, description="external force/torque pulses")


class Box(Section):
    center_m: Vec2 = Field(..., description="world ENU x, y of the box centre [m]")
    size_m: Vec2 = Field(..., description="full extent along x, y [m]")
    height_m: float = F(..., gt=0, hi=5, unit="m", doc="height of the box top above the floor")
    absorption: float = F(0.0, 0, 1, doc="fraction of echoes the top absorbs")


class World(Section):
    floor_absorption: float = F(0.0, 0, 1, doc="fraction of sonar echoes the floor absorbs (carpet, grass)")
    boxes: list[Box] = Field(default_factory=list, description="raised steps on the floor")


class Imu(Section):
    # White noise: MPU-6000 datasheet (InvenSense PS-MPU-6000A-00 rev 3.4):
    # gyro rate noise 0.005 deg/s/sqrt(Hz), accel 400 ug/sqrt(Hz).
    gyro_noise_density: float = F(8.727e-5, 0, 1, unit="rad/s/sqrt(Hz)", doc="gyro white noise")
    accel_noise_density: float = F(3.924e-3, 0, 10, unit="m/s^2/sqrt(Hz)", doc="accel white noise")
    # Bias random walks and the gyro's turn-on bias: the RotorS / PX4 SITL IMU
    # defaults (Furrer et al., RotorS, 2016; from the ADIS16448 datasheet);
    # the MPU-6000 datasheet gives no bias instability.
    gyro_bias_rw: float = F(3.8785e-5, 0, 1, unit="rad/s^2/sqrt(Hz)", doc="gyro bias random walk")
    accel_bias_rw: float = F(6.0e-3, 0, 10, unit="m/s^3/sqrt(Hz)", doc="accel bias random walk")
    gyro_bias_sigma: float = F(8.7e-3, 0, 1, unit="rad/s", doc="turn-on gyro bias, 1 sigma per axis")
    # Accel bias left after the Pixhawk's six-position calibration (which
    # removes the MPU-6000's +-50 mg initial zero-g tolerance): the zero-g
    # drift with temperature, +-35 mg over 0-70 C (X, Y), taken over a 10 C
    # change since calibration: 5 mg = 0.049 m/s^2.  RotorS uses 0.196
    # (20 mg, the uncalibrated ADIS16448's); docs/findings.md flies both.
    accel_bias_sigma: float = F(0.049, 0, 5, unit="m/s^2", doc="accel bias after calibration, 1 sigma per axis")
    noise_scale: float = F(1.0, 0, 1000, doc="attitude-noise knob: multiplies all IMU white noise")
    # MPU-6000 datasheet: gyro sensitivity scale factor tolerance +-3% at 25 C (0: calibrated).
    gyro_scale_error: float = F(0.0, -0.1, 0.1, doc="gyro scale factor error: the gyro reads (1 + this) x the rate")
    # Magnetometer: HMC5883L datasheet, 2 mGauss noise floor in ~0.5 Gauss.
    mag_rate_hz: int = Field(100, ge=1, le=1000, description="magnetometer rate [Hz]")
    mag_noise: float = F(4.0e-3, 0, 1, doc="mag white noise per axis, fraction of the field")
    mag_inclination_deg: float = F(60.0, -90, 90, unit="deg", doc="field dip below the horizon")


class Sonar(Section):
    rate_hz: int = Field(50, ge=1, le=500, description="ranging rate [Hz]")
    temperature_c: float = F(20.0, -40, 60, unit="degC", doc="true air temperature")
    assumed_temperature_c: float = F(20.0, -40, 60, unit="degC", doc="temperature the sensor converts with")
    beam_half_angle_deg: float = F(15.0, 1, 45, unit="deg", doc="half-angle of the beam cone")
    # HC-SR04 (ElecFreaks datasheet): 2 cm to 4 m, 3 mm resolution.
    min_range_m: float = F(0.02, 0, 5, unit="m")
    max_range_m: float = F(4.0, gt=0.05, hi=20, unit="m")
    time_resolution_s: float = F(1.75e-5, 0, 1e-3, unit="s", doc="echo-time quantum, rounded to (3 mm at 20 C)")
    timing_jitter_s: float = F(1.75e-5, 0, 1e-3, unit="s", doc="echo-time jitter, 1 sigma")
    spike_prob: float = F(0.005, 0, 1, doc="probability per sample of an interference echo")
    dropout_prob: float = F(0.01, 0, 1, doc="probability per sample of no echo")
    mount_offset_m: float = F(SONAR_MOUNT_OFFSET_M, 0, 0.5, unit="m",
                              doc="sensor below the CG along body -z: where the simulated transducer ranges from "
                                  "and the offset the estimators add (default: the MJCF's sonar site)")
    outage_start_s: float = F(0.0, 0, 600, unit="s", doc="start of a window with no echo at all")
    outage_duration_s: float = F(0.0, 0, 600, unit="s", doc="its length (0: none)")

    @model_validator(mode="after")
    def _range_order(self):
        if self.min_range_m >= self.max_range_m:
            raise CrossFieldError("min_range_m", f"must be below max_range_m={self.max_range_m}", ("max_range_m",))
        return self


class Oracle(Section):
    rate_hz: int = Field(100, ge=1, le=1000, description="velocity sample rate [Hz]")
    velocity_noise_mps: float = F(0.02, 0, 10, unit="m/s", doc="white noise on the true velocity, per axis")


class Estimator(Section):
    variant: Literal[tuple(VARIANTS)] = Field("oracle", description="a named estimator configuration (estimators/pipeline.py)")


class Baro(Section):
    # MS5611 (Pixhawk's barometer) datasheet: RMS resolution 0.012 mbar at
    # OSR 4096 = 0.10 m at sea level; 9 ms per conversion (~50 Hz with the
    # temperature channel).  The slow drift is an assumption (thermal and
    # airflow effects have no datasheet figure): a Gauss-Markov process.
    rate_hz: int = Field(50, ge=1, le=500, description="[Hz]")
    noise_m: float = F(0.10, 0, 100, unit="m", doc="white noise, 1 sigma")
    drift_sigma_m: float = F(0.3, 0, 100, unit="m", doc="stationary std of the drift (assumption)")
    drift_tau_s: float = F(20.0, gt=0.1, hi=1e5, unit="s", doc="drift correlation time (assumption)")


class Floor(Section):
    texture: str = Field("gravel", min_length=1,
                         description=f"{', '.join(textures.KINDS)}, or an image file (a relative path is taken from the "
                                     "directory of the file that names it; from --set, from the working directory)")
    tile_m: float = F(1.0, gt=0.01, hi=100, unit="m", doc="size of one texture tile on the floor")
    contrast: float = F(1.0, 0, 10, doc="grey-level contrast about the mean")
    checker_m: float = F(0.125, gt=0.001, hi=10, unit="m", doc="checker square size")
    feature_m: float = F(0.1, gt=0.001, hi=10, unit="m", doc="noise base wavelength")
    texture_seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the procedural noise texture")

    @field_validator("texture")
    @classmethod
    def _texture_can_be_made(cls, texture: str) -> str:
        # What the run needs before it flies (the texture bank), checked here so
        # that validate, run and sweep refuse the same inputs.
        why = textures.check(texture)
        if why is not None:
            raise PydanticCustomError("texture", "{why}", {"why": why, "allowed": ", ".join(textures.KINDS) + " or an image file"})
        return texture


class Blob(Section):
    start_m: Vec2 = Field(..., description="position at t = 0, world ENU [m]")
    velocity_mps: Vec2 = Field([0.0, 0.0], description="[m/s]")
    radius_m: float = F(0.25, gt=0.01, hi=5, unit="m")
    darkness: float = F(0.7, 0, 1, doc="fraction of light taken at the centre")


class Camera(Section):
    # PX4Flow-class module: MT9V034 global shutter, 752x480, 6 um pixels, 16 mm lens.
    # 250 Hz: the seed's module computes flow "at rates up to 250 Hz"; the rate that holds 4 m/s of
    # wind at 1 m (docs/findings.md#the-defaults-decided-at-gpu-size).
    rate_hz: int = Field(250, ge=1, le=1000, description="frame rate [Hz]")
    sensor_width_px: int = Field(752, ge=16, le=4096)
    sensor_height_px: int = Field(480, ge=16, le=4096)
    binning: int = Field(4, ge=1, le=16, description="pixels binned per axis")
    pixel_um: float = F(6.0, gt=0.5, hi=50, unit="um", doc="unbinned pixel pitch")
    focal_mm: float = F(16.0, gt=0.5, hi=100, unit="mm")
    exposure: float = F(0.5, gt=0, hi=1, doc="fraction of full well at grey level 1")
    full_well_e: float = F(15850.0, gt=10, hi=1e7, unit="e-", doc="MT9V034: 42 dB peak SNR")
    read_noise_e: float = F(28.0, 0, 1e4, unit="e-", doc="MT9V034: 55 dB dynamic range")
    adc_bits: int = Field(8, ge=0, le=16, description="0: no quantisation")
    flicker_amp: float = F(0.0, 0, 1, doc="relative illumination flicker amplitude")
    flicker_hz: float = F(100.0, 0, 1000, unit="Hz")
    blackout: bool = Field(False, description="lens covered (a degradation test)")
    mount_offset_m: Vec3 | None = Field(None, description="camera position from the CG, body FLU (default: the MJCF's, 4 cm below) [m]")
    people: list[Blob] = Field(default_factory=list, description="moving dark blobs on the floor")

    @model_validator(mode="after")
    def _binning_divides(self):
        if self.sensor_width_px % self.binning or self.sensor_height_px % self.binning:
            raise CrossFieldError("binning", "must divide sensor_width_px and sensor_height_px",
                                  ("sensor_width_px", "sensor_height_px"))
        return self


class Flow(Section):
    method: Literal["lk", "sad"] = Field("lk", description="region flow: iterative Lucas-Kanade or SAD block matching")
    region_px: int = Field(30, ge=8, le=200, description="region size [px]")
    iters: int = Field(8, ge=1, le=50, description="LK iterations")
    levels: int = Field(1, ge=1, le=4, description="LK pyramid levels")
    search_px: int = Field(4, ge=1, le=16, description="SAD search radius [px]")
    min_eig: float = F(5.0, 0, 1e6, unit="DN^2/px^2", doc="texture threshold per region")
    max_flow_px: float = F(8.0, gt=0, hi=100, unit="px/frame")
    lb_mode: Literal["reject", "clip", "off"] = Field("reject", description="Liang-Barsky filter")
    lb_bounds: Literal["robust", "fixed"] = Field("robust")
    lb_origin: Literal["zero", "centre"] = Field(
        "zero", description="where each flow vector's clipped segment starts: the zero flow (the seed's "
                            "'parameterizes the vector Q'), or the bounds' centre (only clip mode differs)")
    lb_k: float = F(3.0, gt=0, hi=100, doc="robust bounds: median +- k * 1.4826 * MAD")
    lb_min_halfwidth_px: float = F(0.3, 0, 100, unit="px")
    lb_fixed_px: Annotated[list[float], at.Len(4, 4)] = Field([-6.0, 6.0, -6.0, 6.0], description="u_min, u_max, v_min, v_max [px]")
    guard: Literal["none", "ncc", "fb"] = Field(
        "none", description="a region guard beyond the seed's pipeline: its match score (ncc) or a forward-backward "
                            "check (fb) flags a textured region whose vector is wrong (estimators/flow.py)")
    guard_ncc_min: float = F(0.7, -1, 1, doc="ncc guard: regions matching worse than this are flagged")
    guard_fb_max_px: float = F(0.5, gt=0, hi=100, unit="px", doc="fb guard: round trips missing by more are flagged")


class Control(Section):
    attitude_hz: int = Field(250, ge=10, le=2000, description="attitude loop rate [Hz]")
    position_hz: int = Field(50, ge=1, le=1000, description="altitude and horizontal loop rate [Hz]")


# Gains and filter noises have no defaults in code: they are data, read from
# the gains file a scenario includes (scenarios/gains/default.toml).
class AttitudeFilterGains(Section):
    kp: float = F(..., 0, 100, unit="rad/s", doc="Mahony proportional gain")
    ki: float = F(..., 0, 100, unit="1/s^2", doc="Mahony bias gain")
    k_mag: float = F(..., 0, 100, doc="heading gain relative to kp")
    accel_gate: float = F(..., 0, 10, doc="accel used where | |a|/g - 1 | below this")


class AltitudeKfGains(Section):
    accel_psd: float = F(..., gt=0, hi=1e4, unit="m^2/s^3", doc="process noise PSD")
    r_m: float = F(..., gt=0, hi=10, unit="m", doc="measurement std (sonar or baro)")
    gate_sigma: float = F(..., gt=0, hi=1e6, doc="innovation gate (1e6: no gate)")
    reset_count: int = Field(..., ge=1, le=1000, description="consistent rejections before re-initialising")
    reset_tol_m: float = F(..., gt=0, hi=10, unit="m", doc="rejections this close are consistent")
    accel_input: bool = Field(..., description="drive the prediction with the accelerometer")


class RateLoopGains(Section):
    kp: Vec3 = Field(..., description="angular accel per rate error [1/s]")
    ki: Vec3 = Field(..., description="[1/s^2]")
    kd: Vec3 = Field(..., description="on the measured rate [-]")
    i_limit: Vec3 = Field(..., description="integrator limit [rad/s^2]")


class AttitudeLoopGains(Section):
    kp: Vec3 = Field(..., description="rate per attitude error [1/s]")
    rate_limit_dps: Vec3 = Field(..., description="[deg/s]")


class AltitudeLoopGains(Section):
    kp_pos: float = F(..., 0, 100, unit="1/s")
    kp_vel: float = F(..., 0, 100, unit="1/s")
    ki_vel: float = F(..., 0, 100, unit="1/s^2")
    i_limit_mps2: float = F(..., 0, 20, unit="m/s^2")
    vel_up_max_mps: float = F(..., gt=0, hi=10, unit="m/s")
    vel_down_max_mps: float = F(..., gt=0, hi=10, unit="m/s")


class HorizontalLoopGains(Section):
    kp_pos: float = F(..., 0, 100, unit="1/s")
    kp_vel: float = F(..., 0, 100, unit="1/s")
    ki_vel: float = F(..., 0, 100, unit="1/s^2")
    i_limit_mps2: float = F(..., 0, 20, unit="m/s^2")
    vel_max_mps: float = F(..., gt=0, hi=20, unit="m/s")
    tilt_max_deg: float = F(..., gt=0, hi=60, unit="deg")


class FlowEstimatorGains(Section):
    q_px: float = F(..., gt=0, hi=100, unit="px/frame", doc="flow KF process noise std per frame")
    r_px: float = F(..., gt=0, hi=100, unit="px/frame", doc="flow KF measurement noise std")
    quality_min: float = F(..., 0, 1, doc="flow below this quality is ignored")
    gate_chi2: float = F(..., gt=0, hi=1e6, doc="innovation gate on the flow KF's 2-dof NIS, where the variant "
                                                  "gates (estimator.variant = paper_guarded)")
    gate_h_min_m: float = F(..., 0, 20, unit="m", doc="flow used only above this height")
    gate_h_max_m: float = F(..., 0, 20, unit="m", doc="and below this height")


class EkfGains(Section):
    accel_psd: float = F(..., gt=0, hi=1e4, unit="m^2/s^3", doc="velocity random walk from accelerometer noise and bias")
    r_range_m: float = F(..., gt=0, hi=10, unit="m")
    flow_noise_px: float = F(..., gt=0, hi=100, unit="px/frame", doc="flow noise at quality 1")
    gate_sigma: float = F(..., gt=0, hi=1e6, doc="range innovation gate")
    gate_chi2_flow: float = F(..., gt=0, hi=1e6, doc="flow gate on the 2-dof normalised innovation")
    reset_count: int = Field(..., ge=1, le=1000, description="consistent rejected ranges before the height re-initialises")
    reset_tol_m: float = F(..., gt=0, hi=10, unit="m", doc="rejected ranges this close are consistent")


class Gains(Section):
    label: str = Field("default", min_length=1, max_length=40,
                       description="name of this gain set (harness tune writes 'tuned'; its comparison pairs the labels)")
    flow: FlowEstimatorGains
    ekf: EkfGains
    baro_kf: AltitudeKfGains
    attitude_filter: AttitudeFilterGains
    altitude_kf: AltitudeKfGains
    rate_loop: RateLoopGains
    attitude_loop: AttitudeLoopGains
    altitude_loop: AltitudeLoopGains
    horizontal_loop: HorizontalLoopGains


class Case(Section):
    name: str = Field(..., min_length=1, max_length=80)
    set: dict[str, Any] = Field(default_factory=dict, description="dotted key -> value")


class RandomDesign(Section):
    method: Literal["sobol", "lhs"] = Field("sobol", description="scrambled Sobol points or a Latin hypercube (scipy.stats.qmc)")
    n: int = Field(..., ge=1, le=100_000, description="number of points")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the scrambling / permutation")
    ranges: dict[str, Annotated[list[float], at.Len(2, 2)]] = Field(..., min_length=1, description="dotted key -> [low, high] (float keys)")

    @model_validator(mode="after")
    def _ordered(self):
        for k, (lo, hi) in self.ranges.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise CrossFieldError(f"ranges.{k}", f"must be [low, high] with low < high (got [{lo}, {hi}])")
        return self

    def points(self) -> list[dict[str, float]]:
        """n points over the box, in a fixed order (space-filling, seeded)."""
        from scipy.stats import qmc
        keys = list(self.ranges)
        d = len(keys)
        eng = qmc.Sobol(d, scramble=True, seed=self.seed) if self.method == "sobol" else qmc.LatinHypercube(d, seed=self.seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Sobol balance warning for n not a power of 2
            u = eng.random(self.n)
        x = qmc.scale(u, [self.ranges[k][0] for k in keys], [self.ranges[k][1] for k in keys])
        return [{k: float(v) for k, v in zip(keys, row)} for row in x]


class Design(Section):
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="dotted key -> values (full factorial)")
    cases: list[Case] = Field(default_factory=list, description="named conditions, crossed with the grid")
    random: RandomDesign | None = Field(None, description="space-filling points, crossed with the cases and the grid")

    @model_validator(mode="after")
    def _no_empty_axis(self):
        for k, values in self.grid.items():
            if not values:
                raise CrossFieldError(f"grid.{k}", "needs at least one value (an empty axis leaves no condition; got [])")
        return self


class TuneExcitation(Excitation):
    """The identification flights' excitation (its start is set by tune.quiet_s)."""
    signal: Literal["none", "step", "doublet", "chirp"] = Field("chirp", description="step, doublet or linear chirp")
    duration_s: float = F(10.0, gt=0, hi=600, unit="s", doc="its length")
    f0_hz: float = F(0.2, gt=0, hi=100, unit="Hz", doc="chirp start frequency")
    f1_hz: float = F(2.0, gt=0, hi=100, unit="Hz", doc="chirp end frequency")
    altitude_mps2: float = F(1.0, 0, 20, unit="m/s^2", doc="added to the altitude loop's vertical acceleration command")
    horizontal_mps2: float = F(0.3, 0, 20, unit="m/s^2", doc="added to the horizontal loop's acceleration command, world x and y")


class TuneDesign(Section):
    ms_max: float = F(1.5, gt=1.0, hi=5, doc="bound on the sensitivity peak |S|, every identified plant")
    mt_max: float | None = F(None, gt=1.0, hi=5, doc="bound on the complementary sensitivity peak |T| (None: off)")
    mks_max: float | None = F(None, gt=0, hi=1e4, doc="bound on |C S|, noise to command (None: off)")
    max_iter: int = Field(60, ge=1, le=1000, description="convex-concave iterations per design step")


class TuneSelect(Section):
    """The judge (harness/apps/judge.py): the design family flown with common random numbers, chosen on one
    set of seeds and confirmed against the start on another; tune never writes gains worse than its start."""
    enabled: bool = Field(True, description="fly the candidates and confirm the winner (off: write the design at tune.design.ms_max, unjudged)")
    ms_grid: list[Annotated[float, at.Gt(1.0), at.Le(5.0)]] = Field(
        [1.3, 1.6, 1.9, 2.2, 2.5], min_length=1, max_length=12,
        description="sensitivity bounds |S| the candidate family is designed at (one bound for every loop)")
    floor_ms: float = F(2.5, gt=1.0, hi=10, doc="margin floor: a candidate's Ms on every identified plant at most this")
    floor_dm_s: float = F(0.05, 0, 5, unit="s", doc="margin floor: a candidate's delay margin on every identified plant at least this")
    metric: str = Field("avg_pos_err_m", min_length=1, description="the rollout row column the candidates are scored by (lower is better)")
    failure_penalty: float = F(1.0, 0, 1e6, doc="a failed or failsafe rollout's score, in the metric's unit "
                                                 "(1 m of average position error: ten times the seed's indoor bound)")
    rollouts: int = Field(8, ge=2, le=100_000, description="selection flights: rollouts per candidate and condition")
    confirm_rollouts: int = Field(16, ge=4, le=100_000, description="confirmation flights (fresh seeds): rollouts of the winner "
                                                                  "and of the start per condition")
    objectives: list[Literal["ki", "load_h2"]] = Field(
        ["ki"], min_length=1, max_length=2,
        description="the design objectives of the candidate family, each at every ms_grid bound: ki (the largest "
                    "load-rejection gain ki_vel kp_pos) and load_h2 (the smallest position variance under a gust-band "
                    "load at the plant input, tuning/pid.py design_cascade)")
    load_corner_hz: float = F(0.3, gt=0, hi=50, unit="Hz",
                              doc="load_h2's load: a first-order low-pass acceleration spectrum with this corner "
                                  "(Dryden's V/L band, not integrating: no integral action is forced)")
    refine_rounds: int = Field(2, ge=0, le=20, description="convex-surrogate steps after the family and its poll "
                                                         "(tuning/surrogate.py; 0: no refinement)")
    refine_radius: float = F(0.3, gt=0, hi=2, doc="the refinement's trust region in log gain (0.3: gains x0.74 to x1.35)")


class Tune(Section):
    """``harness tune``: identification flights, design and noise fit (docs: docs/usage.md "Gain fitting")."""
    loops: list[Literal["altitude", "horizontal"]] = Field(["altitude", "horizontal"], min_length=1,
                                                          description="loops to design (the attitude model is fitted for the horizontal plant)")
    cases: list[str] = Field(default_factory=list, description="design cases to identify and design on (empty: every condition)")
    rollouts: int = Field(3, ge=2, le=100_000, description="identification rollouts per condition")
    holdout_rollouts: int = Field(1, ge=1, le=100_000, description="of which held out for the fit figures")
    quiet_s: float = F(10.0, gt=0, hi=600, unit="s", doc="hover without excitation after flight.hold_start_s (the noise fit's data)")
    excitation: TuneExcitation = TuneExcitation()
    max_delay_s: float = F(0.5, gt=0, hi=2, unit="s", doc="delays searched in the loop fits (the flow pipeline's is about 0.2 s)")
    nrmse_max: float = F(0.9, gt=0, hi=10, doc="a fit is refused when its held-out NRMSE of 1 s predictions is above this "
                                               "fraction of holding the last value's (the model must explain the response)")
    saturation_max: float = F(0.05, 0, 1, doc="fraction of excitation samples at a rotor or tilt limit above which it is refused")
    noise_fit: bool = Field(True, description="fit the sonar and flow filters' noises by ALS")
    design: TuneDesign = TuneDesign()
    select: TuneSelect = TuneSelect()


class Output(Section):
    trace_rollouts: list[Annotated[int, at.Ge(0)]] = Field(default_factory=list, description="rollout indices (per condition) whose time series are kept")
    trace_hz: int = Field(50, ge=1, le=2000, description="time-series sample rate [Hz]")
    record_rollouts: list[Annotated[int, at.Ge(0)]] = Field(
        default_factory=list, description="rollout indices (per condition) written as MCAP flight logs to "
        "RUN_DIR/mcap/ by `harness sweep` (docs/flight-logs.md); `--record K` sets the first K")
    record_image_every: int = Field(
        5, ge=0, le=1000, description="a recorded log's /camera/image keeps every Nth camera frame (1: every "
        "frame, which `harness replay --flow image` needs; 0: none)")


class Spec(Section):
    """A scenario's typed model: every section, validated (one condition's, once a design is expanded)."""
    name: str = Field("scenario", min_length=1, max_length=80)
    description: str = ""
    seed: int = Field(0, ge=0, le=2**31 - 1)
    rollouts: int = Field(16, ge=1, le=1_000_000, description="rollouts per condition")
    sim: Sim = Sim()
    flight: Flight = Flight()
    vehicle: Vehicle = Vehicle()
    wind: Wind = Wind()
    disturbance: Disturbance = Disturbance()
    world: World = World()
    imu: Imu = Imu()
    sonar: Sonar = Sonar()
    baro: Baro = Baro()
    oracle: Oracle = Oracle()
    estimator: Estimator = Estimator()
    floor: Floor = Floor()
    camera: Camera = Camera()
    flow: Flow = Flow()
    control: Control = Control()
    gains: Gains = Field(..., description="loop gains and filter noises (include a gains file)")
    design: Design = Design()
    tune: Tune = Tune()
    output: Output = Output()

    @model_validator(mode="after")
    def _consistent(self):
        hz = self.sim.physics_hz
        for key, rate in (("imu.mag_rate_hz", self.imu.mag_rate_hz), ("sonar.rate_hz", self.sonar.rate_hz),
                          ("camera.rate_hz", self.camera.rate_hz), ("baro.rate_hz", self.baro.rate_hz),
                          ("oracle.rate_hz", self.oracle.rate_hz), ("control.attitude_hz", self.control.attitude_hz),
                          ("control.position_hz", self.control.position_hz), ("output.trace_hz", self.output.trace_hz)):
            if rate > hz or hz % rate:
                raise CrossFieldError(key, f"must divide sim.physics_hz={hz} (got {rate})", ("sim.physics_hz",))
        if self.camera.rate_hz % self.output.trace_hz:
            raise CrossFieldError("output.trace_hz", f"must divide camera.rate_hz={self.camera.rate_hz} "
                                  f"(got {self.output.trace_hz})", ("camera.rate_hz",))
        if self.gains.flow.gate_h_min_m >= self.gains.flow.gate_h_max_m:
            raise CrossFieldError("gains.flow.gate_h_min_m", f"must be below gate_h_max_m={self.gains.flow.gate_h_max_m}",
                                  ("gains.flow.gate_h_max_m",))
        if self.flight.hold_start_s >= self.sim.duration_s:
            raise CrossFieldError("flight.hold_start_s", f"must be below sim.duration_s={self.sim.duration_s}",
                                  ("sim.duration_s",))
        if VARIANTS[self.estimator.variant].horizontal != "oracle":   # the camera flies: the flow needs a region
            c, r = self.camera, self.flow.region_px
            W, H = c.sensor_width_px // c.binning, c.sensor_height_px // c.binning
            if flow_regions(H, W, r) == 0:
                raise CrossFieldError(
                    "flow.region_px", f"no region of {r} px fits the {W} x {H} px binned image "
                    f"(allowed at most {min(W, H) - 2} px here; got {r})",
                    ("camera.binning", "camera.sensor_width_px", "camera.sensor_height_px", "estimator.variant"))
        if self.tune.holdout_rollouts >= self.tune.rollouts:
            raise CrossFieldError("tune.holdout_rollouts", f"must be below tune.rollouts={self.tune.rollouts} "
                                  "(at least one rollout per condition is fitted on)", ("tune.rollouts",))
        for key in ("trace_rollouts", "record_rollouts"):
            bad = [i for i in getattr(self.output, key) if i >= self.rollouts]
            if bad:
                raise CrossFieldError(f"output.{key}", f"indices must be below rollouts={self.rollouts} (got {bad})",
                                      ("rollouts",))
        return self


def flow_regions(height: int, width: int, region: int) -> int:
    """How many regions estimators.flow.region_centres lays on the image (the
    same count, without importing JAX; a test keeps them equal)."""
    return max(0, (width - 2) // region) * max(0, (height - 2) // region)
