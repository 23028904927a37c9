"""``harness tune``: identification flights, loop design and noise fit.

The shell around :mod:`tuning` (the numerics):

1. **Fly** the scenario's conditions (``tune.cases``, or all) with an
   excitation added to the loops (``tune.excitation`` as ``flight.excitation``,
   after a quiet hover of ``tune.quiet_s``), every rollout traced at the
   camera rate (the position-loop rate without a camera).  Failed rollouts
   are classified and counted, never fitted.
2. **Identify** per condition, on the first ``rollouts - holdout_rollouts``
   rollouts, with the fit figure on the held-out ones (tuning.sysid):
   attitude (tilt setpoint -> estimated tilt), vertical (thrust command ->
   estimated climb rate: thrust gain, hover throttle, damping) and horizontal
   (acceleration command -> estimated velocity, through the attitude model,
   so the flow pipeline's lag is in the plant).
3. **Design** the altitude and horizontal cascades (P on position, PI on
   velocity) by convex-concave optimisation, every identified plant at once,
   from the current gains (tuning.pid); margins per plant with python-control.
4. **Fit noises** of the sonar altitude filter and the flow filter by ALS
   from take-off to the excitation: the climb, the hover with its gusts, and
   the dropouts as missing samples (tuning.als).
5. **Write** a gains file of the shape of scenarios/gains/default.toml (label
   "tuned"), validated by loading it, a ``tune.json`` with everything the
   report shows, and a comparison scenario flying both gain sets on the same
   rollouts.

Errors the user can act on are :class:`TuneError` (one line; exit 2) and no
gains file is written then.
"""
from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import functools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from harness import scenario
from harness.scenario import schema, wording
from harness.experiment import rundir, runner
from harness.errors import TuneError

GRAVITY = 9.81


@dataclasses.dataclass
class Record:
    """One rollout's identification data at the position-loop rate."""
    cond: int
    rollout: int
    name: str                 # "case/rNN"
    dt_s: float
    t_s: np.ndarray           # (n,) s
    excite: np.ndarray        # (n,) bool, inside the excitation window
    r_mps2: np.ndarray        # (n, 3) the excitation added: [vertical, world x, world y] m/s^2
    quiet: np.ndarray         # (n,) bool, the quiet hover window
    tilt_sp: np.ndarray       # (n, 2) rad roll, pitch setpoints (with any attitude excitation)
    tilt_est: np.ndarray      # (n, 2) rad estimated roll, pitch
    thrust_cmd: np.ndarray    # (n,) N collective
    h_dot_est: np.ndarray     # (n,) m/s
    a_cmd_w: np.ndarray       # (n, 2) m/s^2 horizontal acceleration command, world (from the tilt setpoints)
    vel_est_w: np.ndarray     # (n, 2) m/s
    saturated: np.ndarray     # (n,) bool: a rotor command at a limit or the tilt setpoint at tilt_max
    sonar_z: np.ndarray       # (m,) m height measurements at the sonar rate from take-off to the excitation
                              #   (NaN: no echo, or outside that window)
    flow_px: np.ndarray       # (f, 2) px/frame at the frame rate, the same window (NaN: below quality_min,
                              #   outside the gate or the window)
    sonar_dt_s: float


# ---------------------------------------------------------------- flights

def id_scenario(scn: scenario.Scenario) -> scenario.Scenario:
    """The identification flights: the scenario's (tune.cases) conditions,
    tune.rollouts each, the quiet window then the excitation, every rollout
    traced at the camera rate."""
    sc, raw, source = scn.spec, scn.tree, scn.source
    t = sc.tune
    quiet0 = sc.flight.hold_start_s
    ex0 = quiet0 + t.quiet_s
    r = copy.deepcopy(raw)
    r["rollouts"] = t.rollouts
    r.setdefault("sim", {})["duration_s"] = ex0 + t.excitation.duration_s + 0.5
    r.setdefault("flight", {})["excitation"] = {**t.excitation.model_dump(), "start_s": ex0}
    cam = sc.camera.rate_hz
    r.setdefault("output", {})["trace_rollouts"] = list(range(t.rollouts))
    camera = any(_camera(c.spec) for c in scn.conditions)
    r["output"]["trace_hz"] = max(cam, sc.control.position_hz) if camera else sc.control.position_hz
    if t.cases:
        names = [c.name for c in sc.design.cases]
        missing = [c for c in t.cases if c not in names]
        if missing:
            raise TuneError(f"{source}: tune.cases: no design case {missing[0]!r} (cases: {', '.join(names) or 'none'})")
        r["design"] = dict(r.get("design", {}))
        r["design"]["cases"] = [c for c in r["design"].get("cases", []) if c.get("name") in t.cases]
    try:
        return scenario.Scenario(source=source, tree=r, spec=scenario.Spec.model_validate(r))
    except Exception as e:  # a tune section that makes an invalid flight (e.g. too long)
        from pydantic import ValidationError
        if isinstance(e, ValidationError):
            raise TuneError(wording._one_line(f"{source} (identification flights)", e)) from None
        raise


def _camera(sc: scenario.Spec) -> bool:
    from estimators.variants import VARIANTS
    return VARIANTS[sc.estimator.variant].horizontal != "oracle"


def records(res: rundir.Run, conds: list[scenario.Condition]) -> tuple[list[Record], list[dict]]:
    """Identification records of the rollouts that flew to the end, and the
    failed ones (classified: condition, rollout, cause, time)."""
    out, failed = [], []
    for row in res.rows:
        ci, r = row["condition"], row["rollout"]
        values, csc = conds[ci]
        name = f"{values.get('case', 'c%d' % ci)}/r{r}"
        if row["failed"]:
            failed.append({"condition": ci, "rollout": r, "name": name, "cause": row.get("failure_cause"),
                           "t_fail_s": row.get("t_fail_s")})
            continue
        out.append(_record(res.traces[(ci, r)], ci, r, name, csc))
    return out, failed


def _record(tr: dict[str, np.ndarray], ci: int, r: int, name: str, sc: scenario.Spec) -> Record:
    trace_hz = sc.output.trace_hz
    pos_hz = sc.control.position_hz
    dec = trace_hz // pos_hz
    # Trace sample k is taken after tick (k+1)*every_trace - 1; with dec samples per
    # position-loop period, the last of each period is just before the next loop update.
    sl = slice(dec - 1, None, dec)
    t = np.asarray(tr["t_s"], np.float64)
    ex = sc.flight.excitation
    quiet0, ex0 = sc.flight.hold_start_s, ex.start_s
    tp = t[sl]
    tilt_sp = np.asarray(tr["tilt_sp_rad"], np.float64)[sl] + np.asarray(tr["excite_tilt_rad"], np.float64)[sl, None]
    rpy = np.asarray(tr["est_rpy_rad"], np.float64)[sl]
    yaw = rpy[:, 2]
    a_h = np.stack([GRAVITY * np.tan(tilt_sp[:, 1]), -GRAVITY * np.tan(tilt_sp[:, 0])], 1)
    c, s = np.cos(yaw), np.sin(yaw)
    a_w = np.stack([c * a_h[:, 0] - s * a_h[:, 1], s * a_h[:, 0] + c * a_h[:, 1]], 1)
    motor = np.asarray(tr["motor_cmd_n"], np.float64)[sl]
    t_max = sc.vehicle.thrust_max_n if sc.vehicle.thrust_max_n is not None else float(_nominal().nominal_thrust_max_n)
    tilt_max = math.radians(sc.gains.horizontal_loop.tilt_max_deg)
    sat = (np.any(motor <= 1e-6, 1) | np.any(motor >= 0.999 * t_max, 1)
           | (np.linalg.norm(np.asarray(tr["tilt_sp_rad"], np.float64)[sl], axis=1) >= 0.999 * tilt_max))
    # The sonar at its own rate: trace samples carry the last sample held.
    son_dec = trace_hz // sc.sonar.rate_hz if trace_hz >= sc.sonar.rate_hz else 1
    ssl = slice(son_dec - 1, None, son_dec)
    ts = t[ssl]
    z = np.asarray(tr["sonar_range_m"], np.float64)[ssl] + sc.sonar.mount_offset_m
    # The noise fit's window: from take-off (the climb) through the hover to the excitation, gusts
    # and dropouts included (the dropouts are missing samples to ALS, not cuts).
    fit0 = sc.flight.takeoff_at_s
    z = np.where(np.asarray(tr["sonar_valid"])[ssl] & (ts >= fit0) & (ts < ex0), z, np.nan)
    flow = np.asarray(tr["flow_px"], np.float64)
    q = np.asarray(tr["flow_quality"], np.float64)
    h = np.asarray(tr["est_h_m"], np.float64)
    g = sc.gains.flow
    use = (q >= g.quality_min) & (h >= g.gate_h_min_m) & (h <= g.gate_h_max_m) & (t >= fit0) & (t < ex0)
    if trace_hz != sc.camera.rate_hz or not _camera(sc):
        use &= False
    return Record(
        cond=ci, rollout=r, name=name, dt_s=1.0 / pos_hz, t_s=tp,
        excite=(tp >= ex0) & (tp < ex0 + ex.duration_s), r_mps2=np.asarray(tr["excite_mps2"], np.float64)[sl],
        quiet=(tp >= quiet0) & (tp < ex0),
        tilt_sp=tilt_sp[:, :2], tilt_est=rpy[:, :2], thrust_cmd=np.asarray(tr["thrust_cmd_n"], np.float64)[sl],
        h_dot_est=np.asarray(tr["est_h_dot_mps"], np.float64)[sl], a_cmd_w=a_w,
        vel_est_w=np.asarray(tr["est_vel_xy_mps"], np.float64)[sl], saturated=sat,
        sonar_z=z, flow_px=np.where(use[:, None], flow, np.nan), sonar_dt_s=1.0 / sc.sonar.rate_hz)


@functools.lru_cache(maxsize=1)
def _nominal():
    """The MJCF airframe's geometry (nominal mass and thrust limit), read once."""
    from harness.world import vehicle
    return vehicle.geometry(vehicle.load_mjmodel(500))


# ---------------------------------------------------------------- identification

def _window(rec: Record, pad_s: float = 1.0) -> slice:
    """The excitation window and pad_s after it (the response to its end)."""
    idx = np.flatnonzero(rec.excite)
    n_pad = int(round(pad_s / rec.dt_s))
    return slice(idx[0], min(len(rec.t_s), idx[-1] + 1 + n_pad))


FIR_S = 2.5     # length of the excitation -> input projection (the closed loop's input sensitivity settles)


def project_on_excitation(train: list[tuple[np.ndarray, np.ndarray]], dt_s: float, n_lag: int | None = None):
    """The two-stage method's first stage (Van den Hof and Schrama, 1993): an
    FIR fit u[k] ~ sum_j h_j r[k-j] + c, pooled over the training records
    [(u, r)], returns a function r -> the part of u the excitation explains.
    In closed loop u also carries the feedback of the measurement noise,
    which correlates with the output and biases a direct fit (the horizontal
    loop's beta came out at 0.08-0.17 instead of about 0.8 on oracle-velocity
    flights); the projected input does not."""
    n_lag = n_lag or int(round(FIR_S / dt_s))

    def design(r):
        X = np.zeros((len(r), n_lag + 1))
        X[:, -1] = 1.0
        for j in range(n_lag):
            X[j:, j] = r[:len(r) - j]
        return X
    X = np.concatenate([design(r) for _, r in train])
    U = np.concatenate([u for u, _ in train])
    h = np.linalg.lstsq(X, U, rcond=None)[0]
    return lambda r: design(r) @ h


def _persistence_nrmse(ys: list[np.ndarray], n: int) -> float:
    """NRMSE of predicting each window of n samples by its first value."""
    err, dev = [], []
    for y in ys:
        for s0 in range(0, len(y) - n + 1, n):
            err.append(y[s0:s0 + n] - y[s0])
            dev.append(y[s0:s0 + n] - np.mean(y))
    return float(np.linalg.norm(np.concatenate(err)) / np.linalg.norm(np.concatenate(dev)))


def identify(recs: list[Record], sc: scenario.Spec, holdout: int, conds) -> dict[str, Any]:
    """Per condition: the attitude, vertical and horizontal fits (tuning.sysid),
    fitted on all but the last `holdout` surviving rollouts.  The vertical and
    horizontal fits use the two-stage method (the input projected on the
    excitation: :func:`project_on_excitation`); the attitude fit is direct.
    Every fit is scored by the NRMSE of 1 s predictions driven by the input
    the loop received, on the fitted and on the held-out rollouts, beside the
    NRMSE of holding the window's first value (``nrmse_holdout_persistence``:
    what a model that explains nothing scores; gusts and sensor noise keep a
    right model's figure above 0)."""
    from tuning import sysid
    t = sc.tune
    out: dict[str, Any] = {"attitude": [], "vertical": [], "horizontal": []}
    by_cond: dict[int, list[Record]] = {}
    for rec in recs:
        by_cond.setdefault(rec.cond, []).append(rec)
    for ci in sorted(by_cond):
        rs = sorted(by_cond[ci], key=lambda x: x.rollout)
        cname = conds[ci][0].get("case", f"c{ci}")
        if len(rs) < 2:
            raise TuneError(f"tune: condition {cname}: {len(rs)} identification rollout(s) flew to the end; "
                            "need 2 (one fitted, one held out): raise tune.rollouts or lower the excitation")
        n_hold = min(holdout, len(rs) - 1)
        train, hold = rs[:-n_hold], rs[-n_hold:]
        sat = float(np.mean(np.concatenate([r.saturated[r.excite] for r in rs])))
        if sat > t.saturation_max:
            raise TuneError(f"tune: condition {cname}: the excitation saturates the actuators in {sat:.1%} of its "
                            f"samples (allowed {t.saturation_max:.0%}); lower tune.excitation's amplitudes")
        dt_s = rs[0].dt_s
        nd = max(1, int(round(t.max_delay_s / dt_s)))
        persistence: dict[str, float] = {}

        def series(rr, u_of, y_of, r_col):
            """[(u, y, r)] per record and axis over the excitation window (and 1 s after)."""
            out = []
            for r in rr:
                w = _window(r)
                u, y = u_of(r)[w], y_of(r)[w]
                cols = range(u.shape[1]) if u.ndim > 1 else [None]
                for ax in cols:
                    rc = r_col if ax is None else r_col + ax
                    out.append((u if ax is None else u[:, ax], y if ax is None else y[:, ax], r.r_mps2[w, rc]))
            return out

        def fit(loop, u_of, y_of, r_col=None, **kw):
            tr_s, ho_s = series(train, u_of, y_of, r_col or 0), series(hold, u_of, y_of, r_col or 0)
            if r_col is None:      # attitude: the input is hardly driven by measurement noise; direct fit
                fit_on = [(u, y) for u, y, _ in tr_s]
                score_tr, score_ho = fit_on, [(u, y) for u, y, _ in ho_s]
            else:
                if not any(np.std(r) > 0 for _, _, r in tr_s):
                    raise TuneError(f"tune: {loop} {cname}: tune.excitation gives this loop no excitation "
                                    "(its amplitude is 0)")
                proj = project_on_excitation([(u, r) for u, _, r in tr_s], dt_s)
                fit_on = [(proj(r), y) for _, y, r in tr_s]
                score_tr, score_ho = [(u, y) for u, y, _ in tr_s], [(u, y) for u, y, _ in ho_s]
            try:
                f = sysid.fit_first_order(fit_on, dt_s, nd, name=f"{loop} {cname}", **kw)
            except sysid.IdentificationError as e:
                raise TuneError(f"tune: {e}") from None
            n_tr, k_tr = f.nrmse(score_tr)
            n_ho, k_ho = f.nrmse(score_ho)
            f = dataclasses.replace(f, nrmse_train=n_tr, nrmse_holdout=n_ho, n_train=k_tr, n_holdout=k_ho)
            pers = _persistence_nrmse([y for _, y, _ in ho_s], int(round(1.0 / dt_s)))
            persistence[loop] = pers
            if not n_ho <= t.nrmse_max * pers:
                raise TuneError(f"tune: {loop} {cname}: held-out NRMSE {n_ho:.2f} is {n_ho / pers:.2f} of holding the "
                                f"last value's {pers:.2f}, above tune.nrmse_max = {t.nrmse_max} (1 s predictions on "
                                f"{len(hold)} held-out rollouts): the model does not explain the response")
            return f

        att = fit("attitude", lambda r: r.tilt_sp, lambda r: r.tilt_est)
        ver = fit("vertical", lambda r: r.thrust_cmd, lambda r: r.h_dot_est, r_col=0)
        hor = fit("horizontal", lambda r: r.a_cmd_w, lambda r: r.vel_est_w, r_col=1,
                  prefilter=att.plant(f"attitude {cname}"))
        ex_rec = hold[0]
        w = _window(ex_rec)
        for key, f, u, y in (("attitude", att, ex_rec.tilt_sp[w, 0], ex_rec.tilt_est[w, 0]),
                             ("vertical", ver, ex_rec.thrust_cmd[w], ex_rec.h_dot_est[w]),
                             ("horizontal", hor, ex_rec.a_cmd_w[w, 0], ex_rec.vel_est_w[w, 0])):
            yhat = f.predict(u, y, int(round(1.0 / dt_s)))
            out[key].append({"condition": ci, "case": cname, "fit": f, "n_train": len(train), "n_holdout": len(hold),
                             "nrmse_holdout_persistence": persistence[key],
                             "example": {"record": ex_rec.name, "t_s": ex_rec.t_s[w], "u": u, "y": y, "yhat": yhat}})
    return out


def design_plants(fits: dict[str, Any], sc: scenario.Spec) -> dict[str, list]:
    """The velocity plants the cascades are designed on, one per condition:
    command (m/s^2) -> estimated velocity (m/s), with the controller's
    half-sample hold delay added (a continuous design of a sampled loop)."""
    from tuning.lti import Plant
    h = 1.0 / sc.control.position_hz
    m_nom = float(_nominal().nominal_mass_kg)
    out: dict[str, list] = {"altitude": [], "horizontal": []}
    for item in fits["vertical"]:
        f = item["fit"]
        # the controller commands thrust = m_nom (g + a_z) (level): d thrust / d a_z = m_nom
        out["altitude"].append(Plant(f"altitude {item['case']}", (m_nom * f.beta,), (1.0, f.lam_per_s), f.delay_s + h / 2))
    for item in fits["horizontal"]:
        out["horizontal"].append(item["fit"].plant(f"horizontal {item['case']}", extra_delay_s=h / 2))
    return out


# ---------------------------------------------------------------- design

LOOP_KEYS = {"altitude": "altitude_loop", "horizontal": "horizontal_loop"}
# (spare, points): the design grid's bounds this much tighter than the stated ones, tried in turn
GRID_SPARES = ((1e-3, 200), (4e-3, 400), (1.6e-2, 800))


def design(plants: dict[str, list], sc: scenario.Spec, curves: bool = True, objective: str = "ki") -> dict[str, Any]:
    """Every loop's cascade designed at tune.design's bounds: the largest ki_eq (objective
    'ki'), or from that design the smallest position variance under tune.select's gust-band
    load ('load_h2': the convex-concave iteration is local, and the ki design is its start)."""
    from tuning import pid
    d = sc.tune.design
    fc = 2 * math.pi * sc.tune.select.load_corner_hz
    load_psd = lambda w: 1.0 / (1.0 + (w / fc) ** 2)
    out = {}
    for loop in sc.tune.loops:
        g = getattr(sc.gains, LOOP_KEYS[loop])
        start = {"kp_pos": g.kp_pos, "kp_vel": g.kp_vel, "ki_vel": g.ki_vel}
        ps = plants[loop]
        # Designed on a grid with a little to spare, so that Ms <= ms_max also holds between its points;
        # checked on margins' finer grid, and designed again denser and tighter if it does not.
        for spare, n_w in GRID_SPARES:
            spec = pid.Spec(ms_max=d.ms_max * (1 - spare), mt_max=d.mt_max and d.mt_max * (1 - spare),
                            mks_max=d.mks_max, w_rps=pid.default_grid(ps, n=n_w))
            x0, scale = _feasible_start(loop, ps, start, spec.ms_max)
            try:
                res = pid.design_cascade(ps, spec, x0, max_iter=d.max_iter)
                if objective == "load_h2":
                    res = pid.design_cascade(ps, spec, dict(zip(res.names, (float(x) for x in res.theta))),
                                             max_iter=d.max_iter, objective="load_h2", load_psd=load_psd)
            except pid.DesignError as e:
                raise TuneError(f"tune: {loop} loop: {e}") from None
            tuned = dict(zip(res.names, (float(x) for x in res.theta)))
            after = [_margins(p, tuned) for p in ps]
            bad = [(p.name, m["ms"]) for p, m in zip(ps, after) if not m["stable"] or m["ms"] > d.ms_max]
            if not bad:
                break
        else:
            raise TuneError(f"tune: {loop} loop: the design's Ms {bad[0][1]:.4f} exceeds {d.ms_max} on plant "
                            f"{bad[0][0]} on the check grid, with the design grid's bound {GRID_SPARES[-1][0]:.1%} tighter")
        before = [_margins(p, start) for p in ps]
        out[loop] = {"start": start, "design_start": x0, "start_scales": scale, "tuned": tuned, "status": res.status, "iterations": res.iterations,
                     "history": list(map(float, res.history)), "binding": res.binding,
                     "plants": [p.to_dict() for p in ps], "margins_start": before, "margins_tuned": after,
                     "spec": {"ms_max": d.ms_max, "mt_max": d.mt_max, "mks_max": d.mks_max},
                     "curves": _curves(ps, start, tuned, spec.w_rps) if curves else None}
    return out


def design_family(plants: dict[str, list], sc: scenario.Spec, start: dict[str, dict], noises: dict):
    """The judge's candidates (harness/apps/judge.py): the start; the design of
    every loop for each of tune.select.objectives at each bound of
    tune.select.ms_grid (one bound for all loops; a bound the design cannot meet
    from this start is skipped and named; a design equal to one already in is
    left out); and,
    where an ALS fit is usable, the start's loops with the fitted noises.
    Returns (candidates, skipped [(bound, reason)])."""
    from harness.apps import judge
    margins = functools.partial(loop_margins, plants, sc)
    start_loops = {loop: dict(start[loop]) for loop in sc.tune.loops}
    cands = [judge.Candidate(judge.START, start_loops, {}, margins(start_loops))]
    skipped = []
    for objective in sc.tune.select.objectives:
        for ms in sc.tune.select.ms_grid:
            at = sc.model_copy(update={"tune": sc.tune.model_copy(update={
                "design": sc.tune.design.model_copy(update={"ms_max": float(ms)})})})
            try:
                d = design(plants, at, curves=False, objective=objective)
            except TuneError as e:
                skipped.append((float(ms), str(e)))
                continue
            loops = {loop: dict(d[loop]["tuned"]) for loop in sc.tune.loops}
            name = f"ms{ms:g}" if objective == "ki" else f"h2ms{ms:g}"
            if any(c.loops == loops for c in cands):     # the same gains as a candidate already in
                continue
            cands.append(judge.Candidate(name, loops, {}, margins(loops), ms_bound=float(ms)))
    fitted = fitted_noises(sc, noises)
    if fitted:
        cands.append(judge.Candidate("noise_fit", start_loops, fitted, margins(start_loops)))
    return cands, skipped


def loop_margins(plants: dict[str, list], sc: scenario.Spec, gset: dict[str, dict]) -> dict[str, list]:
    """A gain set's margins (_margins) on every identified plant of every loop tune designs."""
    return {loop: [{**_margins(p, gset[loop]), "plant": p.name} for p in plants[loop]] for loop in sc.tune.loops}


GAIN_KEYS = ("kp_pos", "kp_vel", "ki_vel")


def refine_stage(scn: scenario.Scenario, plants: dict[str, list], scored: list, progress,
                 show: bool = False) -> dict[str, Any]:
    """Refine with a convex surrogate (tuning/surrogate.py) around the best
    floor-meeting candidate: in log gains of every designed loop (d = 3 per
    loop), a poll of the centre +- tune.select.refine_radius along each axis,
    then tune.select.refine_rounds steps to the PSD quadratic model's
    minimiser in the trust region under the margin floor linearised at the
    centre, each pulled back toward the centre until it meets the floor.
    Every point flies the selection's flights (same seed and conditions:
    common random numbers with the family).  scored:
    [(Candidate, selection score dict)] of the family.  Returns {"candidates":
    [(Candidate, score dict)] of the new points, "steps": [...], "note": str}."""
    from harness.apps import judge
    from tuning import surrogate
    sc = scn.spec
    t = sc.tune.select
    dims = [(loop, k) for loop in sc.tune.loops for k in GAIN_KEYS]
    theta_of = lambda c: np.log([c.loops[loop][k] for loop, k in dims])
    meets = lambda c: c.meets(t.floor_ms, t.floor_dm_s)
    pool = [(c, s) for c, s in scored if meets(c)]
    out: dict[str, Any] = {"candidates": [], "steps": [], "radius": t.refine_radius, "dims": [f"{a}.{b}" for a, b in dims]}
    if t.refine_rounds == 0:
        out["note"] = "off (tune.select.refine_rounds = 0)"
        return out
    if not pool:
        out["note"] = "no flown candidate meets the margin floor: nothing to refine around"
        return out

    def cand(name: str, theta: np.ndarray) -> judge.Candidate:
        loops: dict[str, dict[str, float]] = {loop: {} for loop in sc.tune.loops}
        for (loop, k), v in zip(dims, np.exp(theta)):
            loops[loop][k] = _sig(float(v), 4)
        return judge.Candidate(name, loops, {}, loop_margins(plants, sc, loops))

    def fly(cands: list, display: str) -> list:
        run_ = runner.run(judge.flights(scn, cands, t.rollouts, judge.SELECT_SEED, LOOP_KEYS),
                          judge_batch(t.rollouts), display=display if show else None)
        sc_ = judge.scores(judge.table(run_.rows, run_.conditions, t.metric, t.failure_penalty))
        return [(c, sc_[c.name]) for c in cands]

    def floor_rows(centre: np.ndarray, h: float = 0.02):
        """The margin floor linearised at the centre, per loop: its worst Ms <= floor_ms and
        its smallest delay margin >= floor_dm_s as rows of A theta <= b (finite differences
        in the loop's own log gains; the other loops' gains do not move its margins)."""
        A, b = [], []
        for loop in sc.tune.loops:
            idx = [i for i, (l_, _) in enumerate(dims) if l_ == loop]

            def worst(theta):   # (worst Ms, smallest delay margin) of this loop's plants
                return judge.Candidate("fd", {}, {}, {loop: cand("fd", theta).margins[loop]}).worst()[:2]
            ms0, dm0 = worst(centre)
            g_ms, g_dm = np.zeros(len(dims)), np.zeros(len(dims))
            for i in idx:
                e = np.zeros(len(dims))
                e[i] = h
                ms1, dm1 = worst(centre + e)
                g_ms[i], g_dm[i] = (ms1 - ms0) / h, (dm1 - dm0) / h
            if math.isfinite(ms0) and np.all(np.isfinite(g_ms)):
                A.append(g_ms)
                b.append(t.floor_ms - ms0 + g_ms @ centre)
            if math.isfinite(dm0) and np.all(np.isfinite(g_dm)):
                A.append(-g_dm)
                b.append(dm0 - t.floor_dm_s - g_dm @ centre)
        return np.array(A).reshape(-1, len(dims)), np.array(b)

    def pulled_in(centre: np.ndarray, target: np.ndarray, name: str):
        """The point on centre -> target furthest from the centre that meets the floor (5 halvings)."""
        for frac in (1.0, 0.5, 0.25, 0.125, 0.0625):
            c = cand(name, centre + frac * (target - centre))
            if meets(c):
                return c, frac
        return None, 0.0

    history = list(pool)
    centre_c, _ = min(pool, key=lambda cs: cs[1]["score"])
    centre = theta_of(centre_c)
    r = float(t.refine_radius)
    poll = []
    for i, (loop, k) in enumerate(dims):
        for sgn, tag in ((1.0, "+"), (-1.0, "-")):
            c = cand(f"poll.{loop[0]}.{k}{tag}", centre + sgn * r * np.eye(len(dims))[i])
            if meets(c):
                poll.append(c)
    if poll:
        progress(f"tune: refining around {centre_c.name}: {len(poll)} poll points (log gains +-{r:g}, those inside "
                 f"the margin floor) on the selection flights")
        got = fly(poll, "tune: poll")
        history += got
        out["candidates"] += got
    for rnd in range(1, t.refine_rounds + 1):
        best_c, best_s = min(history, key=lambda cs: cs[1]["score"])
        centre = theta_of(best_c)
        th = np.stack([theta_of(c) for c, _ in history])
        y = np.array([s["score"] for _, s in history])
        A_ub, b_ub = floor_rows(centre)
        target, model = surrogate.step(th, y, centre, r, A_ub, b_ub)
        new, frac = pulled_in(centre, target, f"surrogate{rnd}")
        stepinfo = {"round": rnd, "centre": best_c.name, "centre_score": best_s["score"],
                    "predicted": float(model(target)[0]), "fit_rms": model.rms_residual, "pulled_in": frac}
        moved = new is not None and min(np.max(np.abs(theta_of(new) - theta_of(c))) for c, _ in history) > 0.01 * r
        if not moved:
            stepinfo["stop"] = "the model's minimiser is a point already flown (converged) or outside the floor"
            out["steps"].append(stepinfo)
            break
        progress(f"tune: surrogate round {rnd}: from {best_c.name} ({best_s['score']:.4g}) to a predicted "
                 f"{stepinfo['predicted']:.4g} (fit rms {model.rms_residual:.3g}"
                 + (f", pulled in to {frac:g} of the step by the margin floor" if frac < 1 else "") + ")")
        got = fly([new], f"tune: surrogate round {rnd}")
        stepinfo["score"] = got[0][1]["score"]
        out["steps"].append(stepinfo)
        history += got
        out["candidates"] += got
    out["note"] = f"{len(out['candidates'])} points flown ({len(poll)} poll, {len(out['steps'])} surrogate rounds)"
    return out


def _feasible_start(loop: str, plants, start: dict, ms_max: float) -> tuple[dict, dict]:
    """The convex-concave iteration needs a start that meets the bounds.  The
    scenario's gains are used when they do; otherwise (phase 1) the scaled
    versions of them, kp_pos x {1 .. 0.3}, the velocity PI x {1.5 .. 0.4},
    ki_vel x {1 .. 0.1} further, are searched for the one with the largest
    load-rejection gain ki_vel * kp_pos that is stable with Ms <= ms_max on
    every plant.  Returns (start, the scales used)."""
    from tuning import pid
    P = np.stack([p.freq(MS_GRID_RPS) for p in plants])

    def ms_of(g):
        return float(np.max(_ms_peaks(P, g)))

    def stable(g):
        num, den = pid.cascade_tf(g["kp_pos"], g["kp_vel"], g["ki_vel"])
        return all(pid.margins(p, num, den)["stable"] for p in plants)

    one = {"kp_pos": 1.0, "pi": 1.0, "ki": 1.0}
    if ms_of(start) <= ms_max and stable(start):
        return start, one
    cands = []
    for a in (1.0, 0.8, 0.6, 0.45, 0.3):
        for b in (1.5, 1.25, 1.0, 0.8, 0.6, 0.4):
            for c in (1.0, 0.5, 0.25, 0.1):
                g = {"kp_pos": start["kp_pos"] * a, "kp_vel": start["kp_vel"] * b, "ki_vel": start["ki_vel"] * b * c}
                if ms_of(g) <= ms_max:
                    cands.append((g["kp_pos"] * g["ki_vel"], g, {"kp_pos": a, "pi": b, "ki": c}))
    for _, g, sc in sorted(cands, key=lambda x: -x[0]):
        if stable(g):
            return g, sc
    peaks = _ms_peaks(P, start)
    worst = int(np.argmax(peaks))
    raise TuneError(f"tune: {loop} loop: the start (the scenario's gains) has Ms {peaks[worst]:.2f} > {ms_max} "
                    f"on plant {plants[worst].name}, and no scaled version of it (kp_pos down to 0.3x, the PI 0.4x to 1.5x) is "
                    f"stable with Ms <= {ms_max} on every plant: the bound cannot be met from this start")


MS_GRID_RPS = np.logspace(-3, 3, 3000)   # phase 1's search grid


def _ms_peaks(P: np.ndarray, g: dict) -> np.ndarray:
    """Each plant's peak |S| of the cascade g at the plant input; P: (n_plants,
    n_w) plant responses on MS_GRID_RPS."""
    s = 1j * MS_GRID_RPS
    C = (g["kp_vel"] + g["ki_vel"] / s) * (1 + g["kp_pos"] / s)
    return np.max(1 / np.abs(1 + P * C), axis=-1)


def _margins(plant, gains: dict) -> dict:
    from tuning import pid
    num, den = pid.cascade_tf(gains["kp_pos"], gains["kp_vel"], gains["ki_vel"])
    m = pid.margins(plant, num, den)
    return {k: (float(v) if isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) else v)
            for k, v in m.items()}


def _curves(plants, start: dict, tuned: dict, w: np.ndarray) -> dict:
    """Frequency responses of the loop at the plant input and step /
    disturbance responses, both gain sets, for the report (no simulation)."""
    from tuning import pid
    import control
    out = {"w_rps": np.asarray(w).tolist(), "plants": []}
    tt = np.linspace(0, 8.0, 401)
    for p in plants:
        item = {"name": p.name}
        for label, gset in (("start", start), ("tuned", tuned)):
            num, den = pid.cascade_tf(gset["kp_pos"], gset["kp_vel"], gset["ki_vel"])
            L = p.freq(w) * np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
            item[f"L_{label}"] = {"re": L.real.tolist(), "im": L.imag.tolist()}
            # position-setpoint step and input (load) step, Pade delay; cascade with
            # the P acting on position and the PI on velocity (velocity = s * position)
            G = p.tf()
            s = control.tf("s")
            kpp, kpv, kiv = gset["kp_pos"], gset["kp_vel"], gset["ki_vel"]
            Cv = kpv + kiv / s
            Gx = G / s                                    # command -> position
            r_to_x = control.minreal(Cv * kpp * Gx / (1 + Cv * (1 + kpp / s) * G), verbose=False)
            d_to_x = control.minreal(Gx / (1 + Cv * (1 + kpp / s) * G), verbose=False)
            try:
                _, yr = control.step_response(r_to_x, tt)
                _, yd = control.step_response(d_to_x, tt)
                item[f"step_{label}"] = np.asarray(yr).ravel().tolist()
                item[f"load_{label}"] = np.asarray(yd).ravel().tolist()
            except Exception:   # an unstable start has no finite response to draw
                item[f"step_{label}"] = item[f"load_{label}"] = None
        out["plants"].append(item)
    out["t_s"] = tt.tolist()
    return out


# ---------------------------------------------------------------- noise fit

def fit_noises(recs: list[Record], sc: scenario.Spec) -> dict[str, Any]:
    """ALS from take-off to the excitation (the climb, the hover, its gusts and
    dropouts): the sonar altitude filter (accel_psd, r_m) and the flow filter
    (q_px, r_px).  Dropouts, spikes and gated frames are missing samples that
    the filter predicts through (tuning.als), one record per rollout."""
    from tuning import als
    out: dict[str, Any] = {}
    g = sc.gains
    segs = [als.mask_outliers(r.sonar_z, spike_sigma=5.0) for r in recs]
    try:
        out["altitude_kf"] = als.fit_altitude_kf(segs, recs[0].sonar_dt_s, g.altitude_kf.accel_psd,
                                                 g.altitude_kf.r_m).as_dict()
    except als.AlsError as e:
        out["altitude_kf"] = {"error": str(e)}
    fsegs = [als.mask_outliers(r.flow_px) for r in recs if np.isfinite(r.flow_px).all(axis=1).any()]
    if not fsegs:
        out["flow"] = {"error": "no flow samples from take-off to the excitation (no camera, or every frame gated)"}
        return out
    try:
        out["flow"] = als.fit_flow_kf(fsegs, g.flow.q_px, g.flow.r_px).as_dict()
    except als.AlsError as e:
        out["flow"] = {"error": str(e)}
    return out


# ---------------------------------------------------------------- output

def usable(fit: dict, start: dict) -> str | None:
    """Why an ALS fit is not written into the gains (None: it is): one that
    did not converge, or that put a noise at the PSD constraint's boundary
    (below 1e-3 of the start: the data do not tell it from zero, and a Kalman
    filter with no measurement or process noise is degenerate)."""
    if "values" not in fit:
        return fit.get("error", "not fitted")
    if "NOT converged" in fit.get("note", ""):
        return "ALS did not converge"
    low = [n for n, v in fit["values"].items() if v < 1e-3 * start[n]]
    if low:
        return f"{', '.join(low)} at the PSD boundary (below 1e-3 of the start)"
    return None


def fitted_noises(sc: scenario.Spec, noises: dict) -> dict[str, dict[str, float]]:
    """The ALS fits that may be written (:func:`usable`), per gains section, rounded as written."""
    start = sc.gains.model_dump(mode="json")
    return {sec: {n: _sig(v) for n, v in fit["values"].items()} for sec, fit in noises.items()
            if usable(fit, start[sec]) is None}


def gains_tree(sc: scenario.Spec, loops: dict[str, dict[str, float]], noises: dict[str, dict[str, float]]) -> dict:
    """The scenario's gains with these loops' gains and noise values in, label 'tuned'."""
    g = sc.gains.model_dump(mode="json")
    g["label"] = "tuned"
    for loop, vals in loops.items():
        g[LOOP_KEYS[loop]].update({k: round(v, 4) for k, v in vals.items()})
    for sec, vals in noises.items():
        g[sec].update(vals)
    return g


def start_loops(sc: scenario.Spec) -> dict[str, dict[str, float]]:
    """The scenario's own cascade gains per loop (the start every candidate is judged against)."""
    return {loop: {k: float(getattr(getattr(sc.gains, key), k)) for k in ("kp_pos", "kp_vel", "ki_vel")}
            for loop, key in LOOP_KEYS.items()}


def judge_batch(rollouts: int) -> int | None:
    """The judge's batch size: on a CPU one candidate's condition per batch (every group
    of its flights is a whole number of them, so one compiled shape, and the progress
    display moves per condition; a CPU's throughput per rollout does not grow with the
    batch, BENCHMARKS.md); on an accelerator None, what fits its memory."""
    import jax
    return rollouts if jax.default_backend() == "cpu" else None


def judge_stage(scn: scenario.Scenario, plants: dict[str, list], noises: dict, progress,
                show: bool = False) -> dict[str, Any]:
    """Fly the candidate family (design_family) on the scenario's conditions, choose
    on the selection flights and confirm the winner against the start on fresh seeds
    (harness/apps/judge.py).  Returns the judge's record, with the chosen Candidate
    under "chosen_candidate"."""
    from harness.apps import judge
    sc = scn.spec
    t = sc.tune.select
    cands, skipped = design_family(plants, sc, start_loops(sc), noises)
    start = cands[0]
    others = [c for c in cands if c.name != judge.START]
    # The floor is on the loops tune designs: a candidate that keeps the start's loops (the noise fit)
    # has the start's margins, and the start is judged whatever its margins (it is the fallback).
    ok = [c for c in others if c.meets(t.floor_ms, t.floor_dm_s) or c.loops == start.loops]
    if not others:
        raise TuneError(f"tune: no candidate could be designed at any bound of tune.select.ms_grid "
                        f"({skipped[0][1] if skipped else 'empty grid'})")
    if not ok:
        best = min(others, key=lambda c: (c.worst()[0], -c.worst()[1]))
        ms, dm, where = best.worst()
        raise TuneError(f"tune: no candidate meets the margin floor (Ms <= {t.floor_ms:g} and delay margin >= "
                        f"{t.floor_dm_s:g} s on every plant): the best, {best.name}, reaches Ms {ms:.2f} and delay "
                        f"margin {dm:.3f} s, limited by plant {where}; relax tune.select.floor_ms or floor_dm_s")
    eligible = [start] + ok
    sel_scn = judge.flights(scn, eligible, t.rollouts, judge.SELECT_SEED, LOOP_KEYS)
    n_world = len(sel_scn.conditions) // len(eligible)
    progress(f"tune: judging {len(eligible)} candidates ({', '.join(c.name for c in eligible)}) on {n_world} "
             f"condition(s) x {t.rollouts} rollouts, common random numbers, scored by {t.metric} "
             f"(a failed rollout scores {t.failure_penalty:g})")
    sel = runner.run(sel_scn, judge_batch(t.rollouts), display="tune: selection" if show else None)
    sel_scores = judge.scores(judge.table(sel.rows, sel.conditions, t.metric, t.failure_penalty))
    refine = refine_stage(scn, plants, [(c, sel_scores[c.name]) for c in eligible], progress, show)
    for c, s_ in refine["candidates"]:
        sel_scores[c.name] = s_
    cands = cands + [c for c, _ in refine["candidates"]]
    eligible = eligible + [c for c, _ in refine["candidates"]]
    best = min(eligible, key=lambda c: (sel_scores[c.name]["score"], c.name != judge.START))
    conf = None
    if best.name == judge.START:
        chosen, verdict = start, "the start scored best on the selection flights: its gains are written"
    else:
        progress(f"tune: confirming {best.name} against the start on fresh seeds ({n_world} condition(s) x "
                 f"{t.confirm_rollouts} rollouts each)")
        c_run = runner.run(judge.flights(scn, [start, best], t.confirm_rollouts, judge.CONFIRM_SEED, LOOP_KEYS),
                           judge_batch(t.confirm_rollouts), display="tune: confirmation" if show else None)
        conf = judge.confirm(judge.table(c_run.rows, c_run.conditions, t.metric, t.failure_penalty), best.name)
        if conf["accepted"]:
            chosen = best
            verdict = (f"{best.name} confirmed: {t.metric} x{conf['factor']:.3f} of the start's "
                       f"[{conf['ci95'][0]:.3f}, {conf['ci95'][1]:.3f}] on fresh seeds; its gains are written")
        else:
            chosen = start
            verdict = (f"no candidate beats the start on the confirmation: {best.name} x{conf['factor']:.3f} "
                       f"[{conf['ci95'][0]:.3f}, {conf['ci95'][1]:.3f}] ({conf['why_not']}); the start's gains are written")
    progress(f"tune: {verdict}")
    rec = []
    for c in cands:
        ms, dm, where = c.worst()
        rec.append({"name": c.name, "ms_bound": c.ms_bound, "loops": c.loops, "noises": c.noises, "margins": c.margins,
                    "max_ms": ms, "min_dm_s": dm, "limiting_plant": where,
                    "meets_floor": c.meets(t.floor_ms, t.floor_dm_s), "start_loops": c.loops == start.loops,
                    "selection": sel_scores.get(c.name)})
    return {"select": t.model_dump(mode="json"), "candidates": rec, "skipped": [{"ms": m, "why": w} for m, w in skipped],
            "seeds": {"selection": sel_scn.spec.seed, "confirmation": (sc.seed + judge.CONFIRM_SEED) % (2**31 - 1)},
            "best": best.name, "confirmation": conf, "chosen": chosen.name, "verdict": verdict,
            "refine": {k: v for k, v in refine.items() if k != "candidates"},
            "chosen_candidate": chosen}


def _g(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _sig(x: float, n: int = 3) -> float:
    return float(f"{x:.{n}g}")


def gains_toml(tree: dict, header: list[str]) -> str:
    import tomli_w
    body = tomli_w.dumps({"gains": tree})
    return "\n".join("# " + ln if ln else "#" for ln in header) + "\n\n" + body


def header_lines(sc: scenario.Spec, source: str, info: dict) -> list[str]:
    """The gains file's header: what it was fitted on, the models, margins, solver."""
    lines = [f"Written by `harness tune {source}` at commit {info['commit']} on {info['date']}.",
             f"Scenario {sc.name!r}: {info['n_records']} identification rollouts flew to the end, "
             f"{len(info['failed'])} failed; tune.cases = {sc.tune.cases or 'all'}.",
             "Include it from a scenario (include = [\"gains/tuned.toml\"]); `harness tune` validated it by loading it.", "",
             "Identified models (NRMSE of 1 s predictions; 'hold' = holding the last value, on the held-out rollouts):",
             "model y' = -lam y + beta u(t - delay) + gamma; offset = -gamma/beta, the input that holds y (hover thrust N)",
             "| loop | condition | beta | lam 1/s | delay s | offset | NRMSE train | NRMSE held out | hold |"]
    for key in ("attitude", "vertical", "horizontal"):
        for item in info["fits"][key]:
            f = item["fit"]
            lines.append(f"| {key} | {item['case']} | {_g(f['beta'])} | {_g(f['lam_per_s'])} | {f['delay_s']:.3f} | "
                         f"{_g(f['offset_u'])} | {f['nrmse_train']:.3f} | {f['nrmse_holdout']:.3f} | "
                         f"{item['nrmse_holdout_persistence']:.3f} |")
    lines += ["", "Margins per plant (loop broken at the plant input), start -> tuned:",
              "| loop | plant | Ms | Mt | gain margin | phase margin deg | delay margin s |"]
    for loop, d in info["designs"].items():
        for p, a, b in zip(d["plants"], d["margins_start"], d["margins_tuned"]):
            lines.append(f"| {loop} | {p['name']} | {a['ms']:.2f} -> {b['ms']:.2f} | {a['mt']:.2f} -> {b['mt']:.2f} | "
                         f"{a['gm']:.2f} -> {b['gm']:.2f} | {a['pm_deg']:.1f} -> {b['pm_deg']:.1f} | "
                         f"{a['dm_s']:.3f} -> {b['dm_s']:.3f} |")
    lines += ["", "Design (maximise the load-rejection gain ki_vel * kp_pos subject to Ms <= "
              f"{sc.tune.design.ms_max} on every plant):"]
    for loop, d in info["designs"].items():
        b = d["binding"]
        lines.append(f"  {loop}: {d['status']} after {d['iterations']} iterations; "
                     + ", ".join(f"{k} {d['start'][k]:.3g} -> {d['tuned'][k]:.3g}" for k in d["tuned"])
                     + f"; binding: {b.get('constraint')} on {b.get('plant')} at {b.get('w_rps', float('nan')):.3g} rad/s")
    lines += ["", "Noise fit (ALS from take-off to the excitation, dropouts as missing samples):"]
    for k, v in info["noises"].items():
        why = usable(v, info["start_gains"][k])
        if "values" in v:
            lines.append(f"  {k}: " + ", ".join(f"{n} = {x:.4g}" for n, x in v["values"].items())
                         + f" ({v['n_samples']} samples and {v.get('n_missing', 0)} missing in {v['n_segments']} records; {v['note']})"
                         + (f"; NOT written: {why}, the scenario's values are kept" if why else "; written"))
        else:
            lines.append(f"  {k}: not fitted ({v['error']}); the scenario's values are kept")
    j = info.get("judge")
    if j:
        t = j["select"]
        lines += ["", f"Judged in flight (harness/apps/judge.py): the candidates on the scenario's conditions, "
                      f"{t['rollouts']} rollouts each (seed {j['seeds']['selection']}), common random numbers, "
                      f"scored by mean {t['metric']} (a failed rollout scores {t['failure_penalty']:g}); margin floor "
                      f"Ms <= {t['floor_ms']:g}, delay margin >= {t['floor_dm_s']:g} s on every plant:",
                  "| candidate | Ms bound | max Ms | min delay margin s | floor | score | failed |"]
        for c in j["candidates"]:
            s_ = c["selection"]
            lines.append(f"| {c['name']} | {_g(c['ms_bound'])} | {c['max_ms']:.2f} | {c['min_dm_s']:.3f} | "
                         f"{'meets' if c['meets_floor'] else 'fails'} | {_g(s_['score']) if s_ else 'not flown'} | "
                         f"{(str(s_['n_failed']) + '/' + str(s_['n'])) if s_ else '-'} |")
        for sk in j["skipped"]:
            lines.append(f"  bound {sk['ms']:g}: not designed ({sk['why']})")
        rf = j.get("refine")
        if rf:
            lines.append(f"Refinement (convex quadratic surrogate in log gains of {', '.join(rf['dims'])}, trust "
                         f"region +-{rf['radius']:g}): {rf['note']}")
            for st_ in rf["steps"]:
                lines.append(f"  round {st_['round']}: from {st_['centre']} ({st_['centre_score']:.4g}), predicted "
                             f"{st_['predicted']:.4g}, fit rms {st_['fit_rms']:.3g}"
                             + (f", pulled in to {st_['pulled_in']:g} of the step" if st_["pulled_in"] < 1 else "")
                             + (f", flown {st_['score']:.4g}" if "score" in st_ else f"; stopped: {st_.get('stop')}"))
        cf = j["confirmation"]
        if cf:
            lines.append(f"Confirmation (seed {j['seeds']['confirmation']}, {t['confirm_rollouts']} rollouts per condition, "
                         f"paired): {cf['winner']} / start = {cf['factor']:.3f} [{cf['ci95'][0]:.3f}, {cf['ci95'][1]:.3f}]")
            for w, v in cf["per_condition"].items():
                lines.append(f"  {w}: x{v['factor']:.3f} [{v['ci95'][0]:.3f}, {v['ci95'][1]:.3f}], failed "
                             f"{v['n_failed']} (start {v['n_failed_start']}) of {v['n']}")
        lines.append(f"Written: {j['chosen']} ({j['verdict']}).")
    lines.append("Not designed here: the rate and attitude loops, the EKF's and the barometer filter's noises.")
    return lines


def _dotted(tree: dict, prefix: str = "") -> dict:
    """A nested table as dotted keys (a case's ``set``)."""
    out = {}
    for k, v in tree.items():
        out.update(_dotted(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def compare_raw(source: str, sc: scenario.Spec, raw: dict, gains: dict, where: Path) -> dict:
    """A scenario flying the default and the tuned gains on the same rollouts:
    every design case (or the plain condition) twice, as cases differing only
    in gains.* (one noise group: common random numbers)."""
    base = sc.gains.model_dump(mode="json")
    flat, base_flat = _dotted(gains, "gains."), _dotted(base, "gains.")
    changed = {k: v for k, v in flat.items() if base_flat.get(k) != v}
    orig_cases = [c.model_dump() for c in sc.design.cases] or [{"name": "all", "set": {}}]
    cases = []
    for c in orig_cases:
        cases.append({"name": f"{c['name']}/{base['label']}", "set": {**c["set"], "gains.label": base["label"]}})
        cases.append({"name": f"{c['name']}/tuned", "set": {**c["set"], **changed}})
    import os
    src = Path(source) if Path(source).exists() else scenario.SCENARIO_DIR / source
    inc = os.path.relpath(src.resolve(), where.resolve().parent)   # relative: the tree can move
    return {"include": [inc], "name": f"{sc.name}_tuned_vs_{base['label']}",
            "description": f"{sc.name}: the {base['label']} gains against harness tune's, paired (same rollouts)",
            "design": {**{k: v for k, v in raw.get("design", {}).items() if k != "cases"}, "cases": cases}}


def run(scn: scenario.Scenario, out_gains: Path, work: Path,
        progress=print, compare_path: Path | None = None, show: bool = False) -> dict[str, Any]:
    """The whole tune (flights, fits, design, noise fit) into out_gains and
    work/ (tune.json; the comparison scenario at compare_path, default
    work/compare.toml).  show: a progress display of each stage's flights on
    stderr (rollouts, rate, ETA).  Returns the info written to tune.json."""
    compare_path = compare_path or work / "compare.toml"
    t0 = time.perf_counter()
    sc, raw, source = scn.spec, scn.tree, scn.source
    if sc.tune.select.enabled:
        from harness.apps import judge
        judge.check_metric(sc.tune.select.metric)
    ids = id_scenario(scn)
    isc, conds = ids.spec, ids.conditions
    progress(f"tune: flying {len(conds)} condition(s) x {isc.rollouts} identification rollouts x "
             f"{isc.sim.duration_s:g} s (quiet {sc.tune.quiet_s:g} s, then {isc.flight.excitation.signal} "
             f"{isc.flight.excitation.duration_s:g} s)")
    res = runner.run(ids, display="tune: identification" if show else None)
    t1 = time.perf_counter()
    recs, failed = records(res, conds)
    if not recs:
        raise TuneError(f"tune: all {len(res.rows)} identification rollouts failed "
                        f"({', '.join(sorted({str(f['cause']) for f in failed}))}); no model can be fitted")
    fits = identify(recs, isc, sc.tune.holdout_rollouts, conds)
    plants = design_plants(fits, isc)
    t2 = time.perf_counter()
    designs = design(plants, sc)
    t3 = time.perf_counter()
    noises = fit_noises(recs, isc) if sc.tune.noise_fit else {}
    start_g = sc.gains.model_dump(mode="json")
    for k, v in noises.items():
        v["not_written"] = usable(v, start_g[k])
    t4 = time.perf_counter()
    select = judge_stage(scn, plants, noises, progress, show) if sc.tune.select.enabled else None
    t5 = time.perf_counter()
    info = {
        "scenario": sc.name, "source": source, "commit": rundir.git_commit(),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "n_records": len(recs), "failed": failed, "conditions": [c[0] for c in conds],
        "fits": {k: [{**{kk: vv for kk, vv in item.items() if kk not in ("fit", "example")},
                      "fit": item["fit"].to_dict(), "example": {kk: np.asarray(vv).tolist() if kk != "record" else vv
                                                              for kk, vv in item["example"].items()}}
                     for item in v] for k, v in fits.items()},
        "designs": designs, "noises": noises,
        "timing_s": {"flights": t1 - t0, "identification": t2 - t1, "design": t3 - t2, "noise_fit": t4 - t3,
                     "judge": t5 - t4},
        "judge": None if select is None else {k: v for k, v in select.items() if k != "chosen_candidate"},
        "tune": sc.tune.model_dump(mode="json"), "start_gains": sc.gains.model_dump(mode="json"),
    }
    if select:
        chosen = select["chosen_candidate"]
        tree = gains_tree(sc, chosen.loops, chosen.noises)
    else:
        tree = gains_tree(sc, {loop: d["tuned"] for loop, d in designs.items()}, fitted_noises(sc, noises))
    text = gains_toml(tree, header_lines(sc, source, info))
    # tune validates its own output: the scenario with this gains table must load
    try:
        scenario.Spec.model_validate({**raw, "gains": tree})
    except Exception as e:
        raise RuntimeError(f"harness tune wrote gains that fail the schema (a bug): {e}") from e
    work.mkdir(parents=True, exist_ok=True)
    info["gains"] = tree
    info["gains_file"] = str(out_gains)
    rundir.write_json(work / rundir.TUNE_FILE, _jsonable(info))
    cmp = compare_raw(source, sc, raw, tree, compare_path)
    import tomli_w
    compare_path.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_text(compare_path, f"# The {sc.gains.label} gains against harness tune's on the same rollouts, written by "
                      f"`harness tune {source}` (tune.json: {work / rundir.TUNE_FILE}).\n" + tomli_w.dumps(cmp))
    info["compare_scenario"] = str(compare_path)
    out_gains.parent.mkdir(parents=True, exist_ok=True)
    rundir.write_text(out_gains, text)
    scenario.load(compare_path)              # and the comparison that includes it
    _check_loads(out_gains)
    info["timing_s"]["total"] = time.perf_counter() - t0
    rundir.write_json(work / rundir.TUNE_FILE, _jsonable(info))
    return info


def _check_loads(path: Path) -> None:
    """The gains file on its own must validate as a scenario's gains."""
    import tomllib
    with open(path, "rb") as f:
        tree = tomllib.load(f)
    schema.Gains.model_validate(tree["gains"])


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
