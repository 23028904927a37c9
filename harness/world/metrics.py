"""Streaming metrics over the hold phase, carried in the scan (no traces).

Welford accumulators (count, mean, M2) and running max/sums, per rollout.
The seed's columns come from the true state; estimate errors compare the
estimator's output with the truth.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from estimators.struct import pytree

FAIL_NONE, FAIL_NAN, FAIL_HIT_FLOOR, FAIL_TILT, FAIL_FLYAWAY = 0, 1, 2, 3, 4
# A rollout whose loss-of-position failsafe took over (flight.failsafe) is not a held one either:
# the simulator flies it on (it never freezes it) and the rows give it these causes.
FAIL_FAILSAFE_LEVEL, FAIL_FAILSAFE_LAND = 5, 6
FAIL_CAUSES = {FAIL_NONE: "", FAIL_NAN: "nan", FAIL_HIT_FLOOR: "hit_floor",
               FAIL_TILT: "tilt_over_60deg", FAIL_FLYAWAY: "flyaway",
               FAIL_FAILSAFE_LEVEL: "failsafe_level", FAIL_FAILSAFE_LAND: "failsafe_land"}
FAILSAFE_MODES = ("none", "level", "land")      # flight.failsafe.mode, as FlightParams' code
TILT_LIMIT_COS = float(np.cos(np.deg2rad(60.0)))
FLYAWAY_M = 10.0
# A failsafe landing's touchdown is a landing, not a crash, below this sink rate and tilt
# (faster is an impact: the hit_floor cause).
TOUCHDOWN_VZ_MAX_MPS = 1.5
TOUCHDOWN_TILT_COS = float(np.cos(np.deg2rad(30.0)))


# The flow's tracking histogram (the speed ceiling, issue 17): every airborne camera frame inside
# the flow chain's height gate is binned by the true image motion at the principal point since
# the previous frame (px/frame); counted as used where the estimator takes it (quality at or
# above gains.flow.quality_min), and as tracked where it is used and within
# max(FLOW_TRACK_ABS_PX, FLOW_TRACK_REL x the truth) of it.  Used but not tracked is a wrong
# measurement the estimator took (past the ceiling, a saturated or aliased flow).
FLOW_BIN_PX = 0.5
FLOW_BINS = 48                  # 0 .. 24 px/frame; the last bin holds everything faster
FLOW_TRACK_ABS_PX = 0.5
FLOW_TRACK_REL = 0.10           # a flow 10% off is a 10% velocity error: not tracked


def flow_track_add(hist, true_px, meas_px, quality, quality_min, on):
    """hist (3, FLOW_BINS) frames, used frames, tracked frames; true_px, meas_px (2,) px/frame;
    quality (), quality_min () the estimator's threshold; on () bool, the frame counts."""
    mag = jnp.linalg.norm(true_px)
    k = jnp.minimum((mag / FLOW_BIN_PX).astype(jnp.int32), FLOW_BINS - 1)
    tol = jnp.maximum(FLOW_TRACK_ABS_PX, FLOW_TRACK_REL * mag)
    used = (quality > 0) & (quality >= quality_min)
    ok = used & (jnp.linalg.norm(meas_px - true_px) <= tol)
    hot = (jnp.arange(FLOW_BINS) == k) & on
    return hist + jnp.stack([hot, hot & used, hot & ok]).astype(hist.dtype)


@pytree
class Welford:
    n: jnp.ndarray
    mean: jnp.ndarray
    m2: jnp.ndarray


def welford0(shape=()):
    z = jnp.zeros(shape, jnp.float32)
    return Welford(n=jnp.zeros((), jnp.float32), mean=z, m2=z)


def welford_add(w: Welford, x, on) -> Welford:
    n = w.n + on.astype(w.n.dtype)
    d = x - w.mean
    mean = w.mean + jnp.where(on, d / jnp.maximum(n, 1.0), 0.0)
    m2 = w.m2 + jnp.where(on, d * (x - mean), 0.0)
    return Welford(n=n, mean=mean, m2=m2)


@pytree
class Metrics:
    n: jnp.ndarray            # () hold-phase samples
    pos_err_sum: jnp.ndarray  # () m
    pos_err_max: jnp.ndarray  # () m
    alt: Welford              # true CG height, m
    rp: Welford               # (2,) true roll, pitch, rad
    vel_err_sq: jnp.ndarray   # () (m/s)^2, horizontal velocity estimate
    pos_est_err_sq: jnp.ndarray  # () m^2, dead-reckoned position vs truth
    pos_est_err_max: jnp.ndarray
    alt_est_err_sq: jnp.ndarray  # () m^2, height estimate vs true height above ground
    att_est_err_sq: jnp.ndarray  # () rad^2, roll and pitch estimate errors summed
    yaw_est_err_sq: jnp.ndarray


def init() -> Metrics:
    z = jnp.zeros((), jnp.float32)
    return Metrics(n=z, pos_err_sum=z, pos_err_max=z, alt=welford0(), rp=welford0((2,)),
                   vel_err_sq=z, pos_est_err_sq=z, pos_est_err_max=z, alt_est_err_sq=z,
                   att_est_err_sq=z, yaw_est_err_sq=z)


def accumulate(m: Metrics, on, pos_err, z, rp, vel_err, pos_est_err, alt_est_err, att_err, yaw_err) -> Metrics:
    f = on.astype(jnp.float32)
    return Metrics(
        n=m.n + f,
        pos_err_sum=m.pos_err_sum + f * pos_err,
        pos_err_max=jnp.where(on, jnp.maximum(m.pos_err_max, pos_err), m.pos_err_max),
        alt=welford_add(m.alt, z, on),
        rp=welford_add(m.rp, rp, on),
        vel_err_sq=m.vel_err_sq + f * vel_err ** 2,
        pos_est_err_sq=m.pos_est_err_sq + f * pos_est_err ** 2,
        pos_est_err_max=jnp.where(on, jnp.maximum(m.pos_est_err_max, pos_est_err), m.pos_est_err_max),
        alt_est_err_sq=m.alt_est_err_sq + f * alt_est_err ** 2,
        att_est_err_sq=m.att_est_err_sq + f * att_err,
        yaw_est_err_sq=m.yaw_est_err_sq + f * yaw_err ** 2,
    )


def finalize(m, failed, cause) -> dict[str, np.ndarray]:
    """Per-rollout metric columns (numpy, batch leading) from host arrays."""
    n = np.maximum(np.asarray(m.n), 1.0)
    def std(w):
        m2, cnt = np.asarray(w.m2), np.asarray(w.n)
        cnt = cnt.reshape(cnt.shape + (1,) * (m2.ndim - cnt.ndim))
        return np.sqrt(m2 / np.maximum(cnt - 1.0, 1.0))
    rp_std = np.rad2deg(std(m.rp))  # (B, 2)
    out = {
        "hold_samples": np.asarray(m.n).astype(np.int64),
        "avg_pos_err_m": np.asarray(m.pos_err_sum) / n,
        "max_pos_err_m": np.asarray(m.pos_err_max),
        "alt_mean_m": np.asarray(m.alt.mean),
        "alt_std_m": std(m.alt),
        "roll_std_deg": rp_std[..., 0],
        "pitch_std_deg": rp_std[..., 1],
        "rollpitch_std_deg": rp_std.max(-1),
        "roll_mean_deg": np.rad2deg(np.asarray(m.rp.mean))[..., 0],
        "pitch_mean_deg": np.rad2deg(np.asarray(m.rp.mean))[..., 1],
        "vel_est_rmse_mps": np.sqrt(np.asarray(m.vel_err_sq) / n),
        "pos_est_rmse_m": np.sqrt(np.asarray(m.pos_est_err_sq) / n),
        "pos_est_max_m": np.asarray(m.pos_est_err_max),
        "alt_est_rmse_m": np.sqrt(np.asarray(m.alt_est_err_sq) / n),
        "att_est_rmse_deg": np.rad2deg(np.sqrt(np.asarray(m.att_est_err_sq) / (2 * n))),
        "yaw_est_rmse_deg": np.rad2deg(np.sqrt(np.asarray(m.yaw_est_err_sq) / n)),
    }
    failed = np.asarray(failed)
    no_hold = out["hold_samples"] < 2
    for k in list(out):
        if k != "hold_samples":
            out[k] = np.where(failed | no_hold, np.nan, out[k]).astype(np.float64)
    out["failed"] = failed.astype(bool)
    out["failure_cause"] = np.array([FAIL_CAUSES[int(c)] for c in np.asarray(cause).reshape(-1)]).reshape(failed.shape)
    return out
