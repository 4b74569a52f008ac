#!/usr/bin/env python3
"""Regret of the whole procedure: the controller `twintune tune` delivered
against the best controller of the same law and objective found on the
crystal itself (`robust_ceiling`, the simulated phase run on fresh crystals,
a few thousand trials per seed; the best of its seeds by its own objective).

Both are re-run interleaved, under the law and the rig's drift the tune ran
(`optimize.law`, `optimize.drift`), on a freshly started `rig-sim` of the crystal
(restarted after every round, so wear does not leak in), on the pulse train
and on three random-plateau references no optimiser saw, ROUNDS rounds.
Prints per crystal the mean J of each over all runs, their ratio (1.0 is the
limit), passes (every plateau under 0.5 um, at most 15 % events) and median
events; writes OUT/regret.json.

usage: scripts/regret.py --tune-out DIR --config NAME --ceiling FILES...
           --crystals C1.toml ... [--twintune target/release/twintune]
           [--rounds 3] [--out DIR]
  DIR/<crystal>/<NAME>/tune/result.json is each crystal's tune (the layout
  of scripts/robust_compare.py --out DIR with a config NAME.toml); FILES are
  robust_ceiling outputs of the law that tune ran.
"""
import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(__file__))
from robust_compare import REFS, start_sim, simulate  # noqa: E402


def ceiling_bests(files):
    """Per crystal stem: (tuned objective, params) of the best seed."""
    best = {}
    for f in files:
        crystal = None
        for line in open(f):
            if line.startswith("examples/") or line.startswith("/"):
                parts = [p.strip() for p in line.split("|")]
                crystal = os.path.splitext(os.path.basename(parts[0]))[0]
                tuned = float(parts[1].split()[0])
                viol = float(parts[1].split("(")[1].rstrip(")"))
            elif line.startswith("  params [") and crystal:
                values = [float(x) for x in line.split("[")[1].rstrip("]\n").split(",")]
                names = ["kp_c", "ki_c", "kp_e", "ki_e", "eps_c", "eps_e", "sigma_c", "sigma_e"]
                key = (viol > 0, tuned)  # feasible first, then the objective
                if crystal not in best or key < best[crystal][0]:
                    best[crystal] = (key, dict(zip(names, values)))
                crystal = None
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tune-out", required=True)
    ap.add_argument("--ceiling", nargs="+", required=True)
    ap.add_argument("--config", required=True)
    ap.add_argument("--crystals", nargs="+", required=True)
    ap.add_argument("--twintune", default="target/release/twintune")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="target/regret")
    a = ap.parse_args()
    if a.rounds < 1:
        sys.exit("regret: --rounds must be at least 1")
    os.makedirs(a.out, exist_ok=True)
    bests = ceiling_bests(a.ceiling)
    rows = []
    for crystal in a.crystals:
        cname = os.path.splitext(os.path.basename(crystal))[0]
        res_path = os.path.join(a.tune_out, cname, a.config, "tune", "result.json")
        if cname not in bests or not os.path.exists(res_path):
            print(f"regret: {cname}: no ceiling or no {res_path}; skipped", file=sys.stderr)
            continue
        result = json.load(open(res_path))
        law = result["optimize"].get("law", "paper")
        # the rig's drift the campaign measured: both controllers run with it
        drift = result["optimize"].get("drift")
        pair = {"delivered": result["rig"]["final_params"], "best on the crystal": bests[cname][1]}
        runs = {k: [] for k in pair}
        for rnd in range(a.rounds):
            log = open(os.path.join(a.out, f"{cname}-rig-sim-{rnd}.log"), "w")
            sim, port = start_sim(a.twintune, crystal, 100 + rnd, log)
            dev = f"tcp://127.0.0.1:{port}"
            for _, ref in REFS:
                for k, params in pair.items():  # interleaved
                    r = simulate(a.twintune, dev, params, ref, law, drift)
                    if r:
                        runs[k].append(r)
            sim.kill()
            sim.wait()
        row = {"crystal": cname, "law": law}
        for k, rs in runs.items():
            ratios = [r["events"] / max(r["iterations"], 1) for r in rs]
            row[k] = {
                "mean_cost": statistics.mean(r["cost"] for r in rs),
                "sd_cost": statistics.stdev(r["cost"] for r in rs) if len(rs) > 1 else 0.0,
                "passes": sum(1 for r, q in zip(rs, ratios) if r["plateau_end_error_um"] < 0.5 and q <= 0.15),
                "runs": len(rs),
                "median_event_ratio": statistics.median(ratios),
            }
        row["regret"] = row["delivered"]["mean_cost"] / row["best on the crystal"]["mean_cost"]
        rows.append(row)
        json.dump(rows, open(os.path.join(a.out, "regret.json"), "w"), indent=1)
        print(f"{cname}: regret {row['regret']:.3f}", flush=True)
    print()
    print("| crystal | law | delivered: mean J, passes, median events | best on the crystal: mean J, passes, median events | delivered / best |")
    print("|---|---|---|---|---|")
    for r in rows:
        cell = lambda v: f"{v['mean_cost']:.0f} +- {v['sd_cost']:.0f}, {v['passes']}/{v['runs']}, {v['median_event_ratio']:.3f}"
        print(f"| {r['crystal']} | {r['law']} | {cell(r['delivered'])} | {cell(r['best on the crystal'])} | {r['regret']:.3f} |")


if __name__ == "__main__":
    main()
