"""The estimator step: one pure function, called by the closed loop, by replay
over a logged measurement stream, and by the per-rollout reference engine.

    state, estimate = step(state, measurements, params)

``measurements`` holds the latest sample of every sensor with a validity mask
per sensor (sensors run at different rates; a mask is True on the IMU step at
which a new, in-range sample arrived).  Nothing here knows about the simulator.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from estimators import altitude, attitude, ekf, frames, horizontal
from estimators.struct import pytree, tree_where
from estimators.variants import VARIANTS

HORIZONTAL = ("oracle", "flow", "ekf")
# The height sources a variant's altitude loop holds and its flow is scaled by (Variant.hold_source,
# Variant.scale_source): the sonar's filter, the barometer's, the EKF's; "assumed", the flight's
# altitude setpoint taken as the height (nothing measured; EstimatorParams.assumed_h_m); "none", no
# altitude loop in the hold (a fixed hover throttle from the hold's start, harness/engine/sim.py; the
# climb before it on the barometer).
HEIGHT_SOURCES = ("sonar", "baro", "ekf", "assumed", "none")


@pytree
class VariantCode:
    """A named variant (estimators/variants.py) as data: int32 codes, so every
    variant runs the same compiled program and variants can share a batch."""
    horizontal: jnp.ndarray     # () HORIZONTAL index
    compensation: jnp.ndarray   # () horizontal.COMPENSATIONS index
    flow_kf: jnp.ndarray        # () bool
    hold_source: jnp.ndarray    # () HEIGHT_SOURCES index
    scale_source: jnp.ndarray   # () HEIGHT_SOURCES index
    divergence_removed: jnp.ndarray  # () bool (Variant.divergence == "oracle")
    flow_gate: jnp.ndarray      # () bool (Variant.flow_gate)
    reject_hold: jnp.ndarray    # () bool (Variant.reject_hold)


def variant_code(name: str) -> VariantCode:
    """The codes of a named variant (numpy leaves)."""
    v = VARIANTS[name]
    return VariantCode(
        horizontal=np.int32(HORIZONTAL.index(v.horizontal)),
        compensation=np.int32(horizontal.COMPENSATIONS.index(v.compensation)),
        flow_kf=np.bool_(v.flow_kf), hold_source=np.int32(HEIGHT_SOURCES.index(v.hold_source)),
        scale_source=np.int32(HEIGHT_SOURCES.index(v.scale_source)),
        divergence_removed=np.bool_(v.divergence == "oracle"), flow_gate=np.bool_(v.flow_gate),
        reject_hold=np.bool_(v.reject_hold))



@pytree
class Measurements:
    gyro_rps: jnp.ndarray        # (3,) body FLU
    accel_mps2: jnp.ndarray      # (3,) specific force, body FLU
    mag: jnp.ndarray             # (3,) body FLU, arbitrary unit
    mag_valid: jnp.ndarray       # () bool
    sonar_range_m: jnp.ndarray   # () as reported by the sensor (assumes 20 C)
    sonar_valid: jnp.ndarray     # () bool: new sample, within the driver's range
    baro_alt_m: jnp.ndarray      # () barometric altitude above the take-off point
    baro_valid: jnp.ndarray      # () bool
    vel_mps: jnp.ndarray         # (3,) world ENU (oracle velocity sensor: truth + noise)
    vel_valid: jnp.ndarray       # () bool
    flow_px: jnp.ndarray         # (2,) flow sensor output, px/frame (u, v), averaged regions
    flow_quality: jnp.ndarray    # () fraction of regions kept, 0..1
    flow_valid: jnp.ndarray      # () bool: a new frame's flow arrived


@pytree
class EstimatorParams:
    attitude: attitude.AttitudeParams
    altitude: altitude.AltitudeParams
    baro: altitude.AltitudeParams
    flow: horizontal.FlowNavParams
    ekf: ekf.EkfParams
    dt_s: jnp.ndarray            # () IMU period
    variant: VariantCode
    assumed_h_m: jnp.ndarray     # () m, the CG height the "assumed" source reports (flight.altitude_setpoint_m)


@pytree
class EstimatorState:
    attitude: attitude.AttitudeState
    altitude: altitude.AltitudeState      # sonar
    baro: altitude.AltitudeState          # barometer
    horizontal: horizontal.HorizontalState
    flow: horizontal.FlowNavState
    ekf: ekf.EkfState


@pytree
class Estimate:
    quat_wxyz: jnp.ndarray   # (4,) body->world
    rpy_rad: jnp.ndarray     # (3,) roll, pitch, yaw
    rate_rps: jnp.ndarray    # (3,) body angular rate, bias removed
    h_m: jnp.ndarray         # () height of the CG above ground
    h_dot_mps: jnp.ndarray   # ()
    scale_h_m: jnp.ndarray   # () CG height that scales and gates the flow (the variant's scale_source)
    aided_xy: jnp.ndarray    # () bool, a measurement updated the horizontal velocity this tick
                             #   (a flow frame the chain or the EKF took; the oracle's velocity)
    vel_xy_mps: jnp.ndarray  # (2,) world ENU
    pos_xy_m: jnp.ndarray    # (2,) world ENU, dead-reckoned
    flow_nis: jnp.ndarray    # () the last flow frame's normalised innovation squared (2 dof) in the variant's
                             #   horizontal estimator (the chain's flow KF, or the EKF): the flow gate's statistic


def initial_height(m0: Measurements, p: EstimatorParams):
    """The height the filters start from: the first range plus the sonar's
    offset when it had an echo, else the barometer filter's offset (the CG
    height at rest).  The closed loop's and replay's one rule."""
    return jnp.where(m0.sonar_valid, m0.sonar_range_m + p.altitude.offset_m, p.baro.offset_m)


def init(m0: Measurements, h0_m, pos_xy0_m, p: EstimatorParams) -> EstimatorState:
    """Initial state from the first IMU/mag sample, an initial height and position."""
    att = attitude.init(m0.accel_mps2, m0.mag, p.attitude)
    return EstimatorState(
        attitude=att,
        altitude=altitude.init(jnp.asarray(h0_m, m0.accel_mps2.dtype), p.altitude),
        baro=altitude.init(jnp.asarray(h0_m, m0.accel_mps2.dtype), p.baro),
        horizontal=horizontal.init(pos_xy0_m),
        flow=horizontal.flow_nav_init(frames.quat_wxyz_to_euler(att.quat_wxyz), p.flow),
        ekf=ekf.init(jnp.asarray(h0_m, m0.accel_mps2.dtype)),
    )


def _heights(alt: altitude.AltitudeState, baro: altitude.AltitudeState, kf: ekf.EkfState, assumed_h_m):
    """Each height source's (height (5,) m, its rate (5,) m/s), indexed by HEIGHT_SOURCES: "assumed" is
    the constant assumed_h_m at rest, "none" the barometer's (what the climb flies on)."""
    a = jnp.asarray(assumed_h_m, alt.x.dtype)
    return (jnp.stack([alt.x[0], baro.x[0], kf.x[2], a, baro.x[0]]),
            jnp.stack([alt.x[1], baro.x[1], kf.x[5], jnp.zeros_like(a), baro.x[1]]))


def initial_estimate(s: EstimatorState, p: EstimatorParams) -> Estimate:
    """The estimate an :func:`init` state holds before its first step: the TRIAD attitude, each
    height source's initial height at rest, no rate, no velocity, the initial position, not aided.
    (The closed loop starts from it; tick 0's step replaces it before anything reads it, so the
    engine compiles no estimator step outside its loop.)"""
    v = p.variant
    h, h_dot = _heights(s.altitude, s.baro, s.ekf, p.assumed_h_m)
    q = s.attitude.quat_wxyz
    return Estimate(quat_wxyz=q, rpy_rad=frames.quat_wxyz_to_euler(q), rate_rps=jnp.zeros(3, q.dtype),
                    h_m=h[v.hold_source], h_dot_mps=h_dot[v.hold_source], scale_h_m=h[v.scale_source],
                    aided_xy=jnp.array(False), vel_xy_mps=s.horizontal.vel_xy_mps, pos_xy_m=s.horizontal.pos_xy_m,
                    flow_nis=jnp.zeros((), q.dtype))


def _cond(pred, on, off):
    """on() where pred, else off(): a Python bool picks at trace time; a traced () bool, not batched
    (the tick index's, or the batch's), stays a real branch under vmap, so the work of the branch not
    taken is skipped rather than computed and masked."""
    if isinstance(pred, (bool, np.bool_)):
        return on() if pred else off()
    return jax.lax.cond(pred, on, off)


def step(s: EstimatorState, m: Measurements, p: EstimatorParams, frame_tick=True, ekf_on=True):
    """One IMU period. Returns (state, Estimate).

    frame_tick and ekf_on ((), bool; a Python bool or a traced scalar that is not batched) only skip
    work, never change a result, where their promise holds:
    - frame_tick False promises that m.flow_valid is False (on every rollout of a batch): the flow
      updates of the EKF and the seed's chain are not computed (the closed loop's frames arrive on
      one tick of each camera period, harness/engine/sim.py);
    - ekf_on False promises that the variant's horizontal estimator is not the EKF (on every rollout):
      its predict and updates are not computed (its state is then held, as the variant select holds it).
    """
    att, rate = attitude.step(s.attitude, m.gyro_rps, m.accel_mps2, m.mag, m.mag_valid, p.dt_s, p.attitude)
    a_world = frames.rotate_body_to_world(att.quat_wxyz, m.accel_mps2)
    a_up = a_world[2] - p.attitude.gravity_mps2
    alt = altitude.predict(s.altitude, a_up, p.dt_s, p.altitude)
    alt = altitude.update(alt, m.sonar_range_m, m.sonar_valid, p.altitude)
    baro = altitude.predict(s.baro, a_up, p.dt_s, p.baro)
    baro = altitude.update(baro, m.baro_alt_m, m.baro_valid, p.baro)
    # Every variant's parts are computed and the variant's codes select among
    # them (one compiled program for all variants); ekf_on and frame_tick skip what no rollout uses.
    v = p.variant
    use_ekf = v.horizontal == HORIZONTAL.index("ekf")

    def run_ekf():
        kf = ekf.predict(s.ekf, att.quat_wxyz, m.accel_mps2, rate, p.dt_s, p.ekf, p.attitude.gravity_mps2)
        kf = ekf.update_range(kf, m.sonar_range_m, m.sonar_valid, p.ekf)
        kf = _cond(frame_tick,
                   lambda: ekf.update_flow(kf, m.flow_px, m.flow_quality, m.flow_valid, att.quat_wxyz, rate,
                                           p.flow, p.ekf),
                   lambda: kf)
        return tree_where(use_ekf, kf, s.ekf)

    kf = _cond(ekf_on, run_ekf, lambda: s.ekf)
    h, h_dot = _heights(alt, baro, kf, p.assumed_h_m)
    hold_h, hold_hdot = h[v.hold_source], h_dot[v.hold_source]
    scale_h = h[v.scale_source]
    rpy = frames.quat_wxyz_to_euler(att.quat_wxyz)
    hor_oracle = horizontal.oracle_step(s.horizontal, m.vel_mps[:2], m.vel_valid, p.dt_s)
    hor_ekf = horizontal.HorizontalState(vel_xy_mps=kf.x[3:5], pos_xy_m=kf.x[0:2])
    chain = lambda frame: horizontal.paper_step(
        s.horizontal, s.flow, m.flow_px, m.flow_quality, frame, rpy, rate, scale_h, p.dt_s, p.flow,
        compensation=v.compensation, flow_kf=v.flow_kf, vz_for_divergence=m.vel_mps[2],
        divergence_removed=v.divergence_removed, flow_gate=v.flow_gate, reject_hold=v.reject_hold)
    hor_flow, fs, flow_taken = _cond(frame_tick, lambda: chain(m.flow_valid), lambda: chain(jnp.array(False)))
    use_oracle = v.horizontal == HORIZONTAL.index("oracle")
    hor = tree_where(use_ekf, hor_ekf, tree_where(use_oracle, hor_oracle, hor_flow))
    aided = jnp.where(use_ekf, kf.n_flow_fused > s.ekf.n_flow_fused,
                      jnp.where(use_oracle, m.vel_valid, flow_taken))
    est = Estimate(
        quat_wxyz=att.quat_wxyz, rpy_rad=rpy, rate_rps=rate,
        h_m=hold_h, h_dot_mps=hold_hdot, scale_h_m=scale_h, aided_xy=aided, vel_xy_mps=hor.vel_xy_mps, pos_xy_m=hor.pos_xy_m,
        flow_nis=jnp.where(use_ekf, kf.flow_nis, fs.nis),
    )
    return EstimatorState(attitude=att, altitude=alt, baro=baro, horizontal=hor, flow=fs, ekf=kf), est
