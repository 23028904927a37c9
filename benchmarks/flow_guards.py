"""The flow guards on the photographs (issue 22): false flags below the flow's ceiling, flags past it.

Frame pairs of each photograph rendered by the engine's camera with the default scenario's camera
(noise, ADC and all: paper_table.toml's indoor row, whose rate sets nothing here), at random poses
about the 1 m hover (x, y anywhere on the floor, height 0.8 to 1.2 m, roll and pitch within
+-3 deg, any yaw) and a horizontal move between the two frames that shifts the image by a chosen
amount in a random direction.  Each region's vector comes from the engine's own LK (its kernel);
each guard's statistic is computed on it (estimators/flow.match_ncc, forward_backward_px), and a
region counts as flagged where it is textured and in range (valid without a guard) and the guard
rejects it.  "Right" is the tracking histogram's tolerance (harness/world/metrics.py: within
max(0.5 px, 10%) of the true image motion at the principal point).

    python benchmarks/flow_guards.py --pairs 200 [--out findings/flow_guards.json]

prints a Markdown table: per photograph, guard and band of true shift, the regions valid, the
share of right regions flagged (false flags; target <= 1% below the ceiling), the share of wrong
regions flagged (detections), and the share of frames whose quality falls below the estimator's
quality_min with the guard (frames it would reject), against without it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BANDS = {"below (0-6 px)": (0.0, 6.0), "past (10-16 px)": (10.0, 16.0)}
KINDS = ("gravel", "grass", "brick")


def setup(kind: str):
    """(engine, one rollout's batched Params, texture bank) of the default scenario over one photograph."""
    from harness import scenario
    from harness.engine import params
    from harness.experiment import runner
    sc = scenario.load(ROOT / "scenarios" / "paper_table.toml",
                       ["design.cases=[]", "estimator.variant=paper", f"floor.texture={kind}", "rollouts=1", "output.trace_rollouts=[]"]).spec
    eng = runner.engine(params.static_of(sc))
    p = params.batch_params([(0, sc, 0, 1)], 1, sc.seed, eng.geo)
    bank, _ = params.texture_bank([sc])
    return eng, p, bank


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200, help="frame pairs per photograph and band")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ncc-min", type=float, default=None, help="the ncc guard's threshold (default: the schema's)")
    ap.add_argument("--fb-max-px", type=float, default=None, help="the fb guard's threshold (default: the schema's)")
    ap.add_argument("--out", type=Path, default=None, help="write the table as JSON here too")
    a = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    from estimators import flow as est_flow, frames
    from harness.world import camera
    rows = []
    for kind in KINDS:
        eng, p, bank = setup(kind)
        rng = np.random.default_rng(a.seed)
        p1 = jax.tree_util.tree_map(lambda x: x[0], p)
        fp = p1.flow
        ncc_min = float(fp.guard_ncc_min) if a.ncc_min is None else a.ncc_min
        fb_max = float(fp.guard_fb_max_px) if a.fb_max_px is None else a.fb_max_px
        q_min = float(p1.est.flow.quality_min)
        H, W = eng.static.cam_shape
        centres = est_flow.region_centres(H, W, fp.region_px)
        cam_b = np.asarray(p1.camera.pos_b_m)
        f_px = float(p1.camera.f_px)

        @jax.jit
        def one(qa, qb, key):
            ka, kb = jax.random.split(key)
            ia = camera.render(qa, jnp.float32(0.0), ka, p1.camera, bank, p1.boxes, (H, W))
            ib = camera.render(qb, jnp.float32(0.0), kb, p1.camera, bank, p1.boxes, (H, W))
            ia, ib = jnp.clip(jnp.round(ia), 0, 255), jnp.clip(jnp.round(ib), 0, 255)   # the 8-bit ADC
            d, valid = est_flow.region_flow(ia, ib, fp)
            ncc = est_flow.match_ncc(ia, ib, centres, fp.region_px, d)
            fb = est_flow.forward_backward_px(ia, ib, centres, d, fp.region_px, fp.iters, fp.levels)
            true_px, _ = camera.image_offset_px(qb, p1.camera.pos_b_m, p1.camera.f_px,
                                                camera.axis_floor_point(qa, p1.camera.pos_b_m)[0])
            return d, valid, ncc, fb, true_px

        for band, (lo, hi) in BANDS.items():
            acc = {g: {"right": 0, "right_flagged": 0, "wrong": 0, "wrong_flagged": 0, "frames_low": 0} for g in ("none", "ncc", "fb")}
            n_valid = 0
            for i in range(a.pairs):
                h = rng.uniform(0.8, 1.2)
                rpy = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(-np.pi, np.pi)])
                xy = rng.uniform(-3.0, 3.0, 2)
                mag, ang = rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)
                # a move of the vehicle by dx shifts the floor's image by about f dx / h_cam
                h_cam = h + cam_b[2]
                dxy = mag * h_cam / f_px * np.array([np.cos(ang), np.sin(ang)])
                q = np.asarray(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32)))
                qa = jnp.asarray(np.concatenate([[*xy, h], q]), jnp.float32)
                qb = jnp.asarray(np.concatenate([[*(xy + dxy), h], q]), jnp.float32)
                d, valid, ncc, fb, true_px = (np.asarray(x) for x in one(qa, qb, jax.random.key(a.seed * 100003 + i)))
                err = np.linalg.norm(d - true_px, axis=-1)
                right = valid & (err <= max(0.5, 0.1 * np.linalg.norm(true_px)))
                wrong = valid & ~right
                n_valid += int(valid.sum())
                for g, ok in (("none", np.ones_like(valid)), ("ncc", ncc >= ncc_min), ("fb", fb <= fb_max)):
                    r = acc[g]
                    r["right"] += int(right.sum()); r["right_flagged"] += int((right & ~ok).sum())
                    r["wrong"] += int(wrong.sum()); r["wrong_flagged"] += int((wrong & ~ok).sum())
                    r["frames_low"] += int((valid & ok).sum() / len(valid) < q_min)
            for g, r in acc.items():
                rows.append({"photograph": kind, "band": band, "guard": g, "pairs": a.pairs,
                             "threshold": {"none": None, "ncc": ncc_min, "fb": fb_max}[g], "regions_valid": n_valid, **r,
                             "false_flag_frac": r["right_flagged"] / max(r["right"], 1),
                             "detect_frac": r["wrong_flagged"] / max(r["wrong"], 1) if r["wrong"] else None,
                             "frames_low_frac": r["frames_low"] / a.pairs})
            print(f"{kind} {band} done", file=sys.stderr, flush=True)
    print(f"Photographs x bands, {a.pairs} pairs each (seed {a.seed}); quality_min {q_min}\n")
    print("| photograph | true shift | guard | regions valid | right: flagged (false flags) | wrong: flagged | frames below quality_min |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        thr = "" if r["threshold"] is None else f" ({r['threshold']:g})"
        det = "-" if r["detect_frac"] is None else f"{r['wrong_flagged']} of {r['wrong']} = {100 * r['detect_frac']:.1f}%"
        print(f"| {r['photograph']} | {r['band']} | {r['guard']}{thr} | {r['regions_valid']} | "
              f"{r['right_flagged']} of {r['right']} = {100 * r['false_flag_frac']:.2f}% | {det} | "
              f"{r['frames_low']} of {r['pairs']} = {100 * r['frames_low_frac']:.1f}% |")
    if a.out:
        a.out.write_text(json.dumps({"pairs": a.pairs, "seed": a.seed, "quality_min": q_min, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
