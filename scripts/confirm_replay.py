#!/usr/bin/env python3
"""Replays another confirm-stage rule on finished scripts/rig_compare.sh runs.

Rule: keep the simulated optimum unless the confirm stage's best candidate
is ahead of it by more than z standard errors of the difference of means.
Where the rule switches to the simulated optimum, the delivered controller's
re-run J becomes the peer protocol's re-run of the start point ("J start");
the crystal's state after a different check trial is not modelled.

usage: scripts/confirm_replay.py RUN_DIR [RUN_DIR ...] [--z 0,0.5,1,2]
"""
import json
import statistics as st
import sys


def rows(summary_md):
    out = {}
    for line in open(summary_md):
        if line.startswith("| ") and not line.startswith("| crystal | cond") and line.count("|") > 10:
            f = [x.strip() for x in line.strip("|\n").split("|")]
            out[(f[0], f[1])] = dict(refine=float(f[2]), start=float(f[3]), cmaes=float(f[5]))
    return out


def main(argv):
    zs = [0.0, 0.5, 1.0, 2.0]
    dirs = []
    it = iter(argv)
    for a in it:
        if a == "--z":
            zs = [float(x) for x in next(it).split(",")]
        else:
            dirs.append(a)
    if not dirs:
        sys.exit(__doc__)
    for d in dirs:
        conds = rows(f"{d}/summary.md")
        for z in zs:
            ratios, changed = [], 0
            for (crystal, _cond), v in conds.items():
                confirm = json.load(open(f"{d}/{crystal}/tune/result.json"))["rig"]["confirm"]
                sim = [k for k in confirm if k["source"] == "simulated optimum"]
                best = min(confirm, key=lambda k: k["mean"])
                keep_sim = False
                if sim and best["source"] != "simulated optimum":
                    a, b = best["costs"], sim[0]["costs"]
                    se = (st.variance(a) / len(a) + st.variance(b) / len(b)) ** 0.5
                    keep_sim = sim[0]["mean"] - best["mean"] <= z * se
                changed += keep_sim
                j = v["start"] if keep_sim else v["refine"]
                ratios.append(j / v["cmaes"])
            print(
                f"{d}  z {z:g}: mean ratio vs CMA-ES {sum(ratios) / len(ratios):.3f}, "
                f"max {max(ratios):.3f}, worse in {sum(r > 1 for r in ratios)}/{len(ratios)}, "
                f"conditions switched {changed}"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
