"""``harness diagnose LOG``: the flow sensor's axes, sign, scale and time offset, from a log's rotation.

Under a rotation the flow sensor sees the rotation itself: PX4's `pixel_flow`
is "positive for a RH rotation of the sensor about the body axis", so over a
frame it equals the gyro's integral about body x and y (FRD), and a
translation adds v / h on top (docs/flight-logs.md, "PX4 ULog").  With the
contract's image axes, the rad a frame's flow stands for are
theta = (v / f, -u / f) (harness.experiment.ulog.pixel_flow_of_flow_px).

The fit, by least squares over the frames with enough rotation:

    theta_k = M g_k(tau),   g_k(tau) = the gyro's integral over the frame's
                            interval moved by tau (the flow late by tau)

both high-passed (a 1 s moving mean removed, which takes off the slow
translational flow), tau on a 1 ms grid refined by a parabola, M (2 x 2)
solved at each tau.  M is then read as a scale times a rotation by psi
(what SENS_FLOW_ROT corrects, in 45 deg steps) or times a reflection (an
inverted or a swapped axis: no SENS_FLOW_ROT explains it), whichever holds
more of M; the nearest signed permutation names the axes in words.  What
the log's parameters say (after the importer applied SENS_FLOW_ROT and
SENS_FLOW_SCALE) is identity, scale 1 and no offset.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from harness.errors import LogError
from harness.experiment import flightlog

MIN_RATE_RPS = 0.3          # frames whose gyro rate (x, y norm) is above this count as rotation
MIN_FRAMES = 100            # and at least this many of them (2 s at 50 Hz) for a fit
TAU_MAX_S = 0.15
HIGHPASS_S = 1.0


def _read(path: Path) -> flightlog.Log:
    """The log (a .ulg or .bin imported on the fly)."""
    from harness.experiment import imports
    with imports.as_mcap(Path(path)) as (mc, _):
        log = flightlog.read(mc)
    log.path = Path(path)
    return log


def _moving_mean(x: np.ndarray, t_s: np.ndarray, width_s: float) -> np.ndarray:
    """Centred moving mean of x (n, k) over width_s of time (the samples' own spacing)."""
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, 0)])
    lo = np.searchsorted(t_s, t_s - width_s / 2, side="left")
    hi = np.searchsorted(t_s, t_s + width_s / 2, side="right")
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def _signed_permutations():
    for swap in (False, True):
        for sx in (1, -1):
            for sy in (1, -1):
                P = np.array([[0.0, 1.0], [1.0, 0.0]]) if swap else np.eye(2)
                yield P * np.array([[sx], [sy]])


def describe_mapping(P: np.ndarray) -> str:
    """A signed permutation (flow = P gyro) in words."""
    names = ("x", "y")
    parts = []
    for i in range(2):
        j = int(np.argmax(np.abs(P[i])))
        s = "+" if P[i, j] > 0 else "-"
        parts.append(f"flow {names[i]} = {s}gyro {names[j]}")
    return ", ".join(parts)


def fit(t_flow_s, theta, dt_s, t_imu_s, gyro_frd) -> dict[str, Any]:
    """The fit of the module docstring.  t_flow_s (n,) frame stamps, theta (n, 2)
    rad per frame (body x, y, PX4's sign), dt_s (n,) frame intervals; t_imu_s
    (m,), gyro_frd (m, 3) rad/s.  Returns {"n_frames", "n_rotating", "tau_s",
    "M", "scale", "psi_deg", "kind" ("rotation"/"reflection"), "mapping"
    (words), "sens_flow_rot_change" (45 deg steps, rotations only), "r2"}, or
    {"n_frames", "n_rotating", "too_few": reason}."""
    t_flow_s = np.asarray(t_flow_s, np.float64)
    theta = np.asarray(theta, np.float64)
    dt_s = np.asarray(dt_s, np.float64)
    ti = np.asarray(t_imu_s, np.float64)
    g = np.asarray(gyro_frd, np.float64)[:, :2]
    # the gyro's integral, its samples taken as the rate at their stamps (trapezoids)
    cum = np.concatenate([[np.zeros(2)], np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(ti)[:, None], 0)])
    integ = lambda t: np.stack([np.interp(t, ti, cum[:, a]) for a in range(2)], -1)

    def g_of(tau):
        return integ(t_flow_s - tau) - integ(t_flow_s - dt_s - tau)

    inside = (t_flow_s - dt_s - TAU_MAX_S >= ti[0]) & (t_flow_s + TAU_MAX_S <= ti[-1])
    rate = np.linalg.norm(g_of(0.0), axis=1) / np.where(dt_s > 0, dt_s, np.inf)
    use = inside & (rate > MIN_RATE_RPS) & np.all(np.isfinite(theta), axis=1)
    out: dict[str, Any] = {"n_frames": int(len(t_flow_s)), "n_rotating": int(use.sum())}
    if use.sum() < MIN_FRAMES:
        out["too_few"] = (f"{int(use.sum())} frames with a gyro rate above {MIN_RATE_RPS} rad/s (a fit needs "
                          f">= {MIN_FRAMES}); fly a few seconds of roll and pitch rocking")
        return out
    th_hp = theta - _moving_mean(theta, t_flow_s, HIGHPASS_S)
    taus = np.arange(-TAU_MAX_S, TAU_MAX_S + 1e-9, 0.001)
    res = np.empty(len(taus))
    for i, tau in enumerate(taus):
        G = g_of(tau)
        G = G - _moving_mean(G, t_flow_s, HIGHPASS_S)
        X, Y = G[use], th_hp[use]
        M = np.linalg.lstsq(X, Y, rcond=None)[0].T                 # theta = M g
        res[i] = float(np.sum((Y - X @ M.T) ** 2))
    k = int(np.argmin(res))
    tau = taus[k]
    if 0 < k < len(taus) - 1:                                      # parabola through the three around the minimum
        a, b, c = res[k - 1], res[k], res[k + 1]
        den = a - 2 * b + c
        if den > 0:
            tau = taus[k] + 0.5 * (a - c) / den * (taus[1] - taus[0])
    G = g_of(tau)
    G = G - _moving_mean(G, t_flow_s, HIGHPASS_S)
    X, Y = G[use], th_hp[use]
    M = np.linalg.lstsq(X, Y, rcond=None)[0].T
    r2 = 1.0 - float(np.sum((Y - X @ M.T) ** 2)) / float(np.sum((Y - Y.mean(0)) ** 2))
    # scale x rotation, or scale x reflection (closed forms), whichever holds more of M
    s_rot = 0.5 * math.hypot(M[0, 0] + M[1, 1], M[1, 0] - M[0, 1])
    s_ref = 0.5 * math.hypot(M[0, 0] - M[1, 1], M[1, 0] + M[0, 1])
    if s_rot >= s_ref:
        kind, scale = "rotation", s_rot
        psi = math.degrees(math.atan2(M[1, 0] - M[0, 1], M[0, 0] + M[1, 1]))
    else:
        kind, scale = "reflection", s_ref
        psi = math.degrees(math.atan2(M[1, 0] + M[0, 1], M[0, 0] - M[1, 1]))
    P = max(_signed_permutations(), key=lambda P: float(np.sum(P * M)))
    out.update({"tau_s": float(tau), "M": M.tolist(), "scale": float(scale), "psi_deg": float(psi), "kind": kind,
                "mapping": describe_mapping(P), "r2": r2})
    if kind == "rotation":
        # flow = R(psi) gyro: the sensor is turned by -psi, which SENS_FLOW_ROT = -psi / 45 deg turns back
        out["sens_flow_rot_change"] = int(round(-psi / 45.0)) % 8
    return out


def diagnose(path: Path) -> dict[str, Any]:
    """The flow diagnosis of one log: the fit (:func:`fit`) and its verdict in words."""
    log = _read(path)
    for t in ("/imu", "/flow"):
        if t not in log.times:
            raise LogError(f"{path}: {t} missing: the flow diagnosis needs /imu and /flow")
    cam = flightlog.camera_metadata(log)
    fm = log.messages["/flow"]
    ok = np.asarray([not flightlog.is_invalid_flow(m) and m["quality"] > 0 for m in fm])
    t_f = log.times["/flow"][ok] / 1e9
    px = np.asarray([m["flow_px"] for m in fm], np.float64)[ok]
    dt = np.asarray([m["dt"] for m in fm], np.float64)[ok]
    from harness.experiment import ulog
    theta = ulog.pixel_flow_of_flow_px(px, float(cam["fx"]))
    imu = log.messages["/imu"]
    gyro = ulog.body_flu_of_frd(np.asarray([m["gyro"] for m in imu], np.float64))
    out = fit(t_f, theta, dt, log.times["/imu"] / 1e9, gyro)
    out["log"] = str(path)
    px4 = log.metadata.get("px4", {})
    out["log_says"] = {"topic": json.loads(px4.get("topics", "{}")).get("/flow", "/flow"),
                       "mapping": "flow x = +gyro x, flow y = +gyro y", "scale": 1.0, "tau_s": 0.0}
    out["verdict"] = verdict(out)
    return out


def verdict(r: dict[str, Any]) -> list[str]:
    """The diagnosis in words, one line each: what explains the log against what its parameters say."""
    if "too_few" in r:
        return [f"not enough rotation to diagnose: {r['too_few']}"]
    lines = [f"axes: {r['mapping']} ({r['kind']} {r['psi_deg']:.0f} deg; the log's parameters say "
             f"{r['log_says']['mapping']}); fit R^2 {r['r2']:.3f} on {r['n_rotating']} rotating frames"]
    ident = r["kind"] == "rotation" and abs(((r["psi_deg"] + 180) % 360) - 180) < 10
    if ident:
        lines.append("axes and signs: as the parameters say")
    elif r["kind"] == "rotation":
        lines.append(f"the flow is turned by {r['psi_deg']:.0f} deg against the body: SENS_FLOW_ROT should be "
                     f"{r['sens_flow_rot_change']} step(s) of 45 deg more than the log's")
    else:
        lines.append("a mirrored axis (an inverted or a swapped one): no SENS_FLOW_ROT explains it; "
                     "check the sensor's mounting and its driver's axes")
    s = r["scale"]
    lines.append(f"scale: the flow reads {s:.3f} x the rotation" + (
        "" if abs(s - 1) < 0.05 else f" (divide SENS_FLOW_SCALE by {s:.3f}, or check the focal length)"))
    tau = r["tau_s"] * 1e3
    lines.append(f"time offset: the flow lags the IMU by {tau:.1f} ms" + (
        "" if abs(tau) < 5 else " (a flow delay the estimator should model)"))
    return lines
