#!/usr/bin/env python3
"""Robust scoring under test (issue 16): per crystal and tune config,
`twintune tune --device tcp://...` against a fresh `rig-sim` of the crystal,
then the delivered controller (`rig.final_params`) re-run on the same device
under the law it was tuned for (`optimize.law`, with `optimize.drift`),
interleaved, REPEAT times each on the pulse train and on three random-plateau
references no optimiser saw (seeds 9001-9003, half the steps small).

A re-run passes when every plateau ends below 0.5 um and at most 15 % of its
iterations fire (issue 16's target). Prints a markdown table and writes
OUT/summary.json.

usage: scripts/robust_compare.py --configs A.toml B.toml --crystals C1.toml C2.toml
           [--twintune target/release/twintune] [--out DIR] [--repeat 3] [--seed 1]
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

REFS = [
    ("pulse train", "pulse:40,100,200"),
    ("random 9001", "random:40,100,50,150,9001,0.5"),
    ("random 9002", "random:40,100,50,150,9002,0.5"),
    ("random 9003", "random:40,100,50,150,9003,0.5"),
]


def start_sim(tt, crystal, seed, log):
    p = subprocess.Popen([tt, "rig-sim", "--listen", "127.0.0.1:0", "--crystal", crystal,
                          "--seed", str(seed)], stdout=log, stderr=subprocess.STDOUT)
    for _ in range(200):
        time.sleep(0.05)
        with open(log.name) as f:
            m = re.search(r"listening on 127\.0\.0\.1:(\d+)", f.read())
        if m:
            return p, int(m.group(1))
        if p.poll() is not None:
            break
    sys.exit(f"robust_compare: rig-sim for {crystal} did not come up; see {log.name}")


def simulate(tt, dev, params, ref, law, drift=None):
    """One closed loop of `params` under `law`; `drift` (result.json's
    `optimize.drift`: the rig's drift the campaign ran the thermal law with)
    goes in the params file, as in the controller.toml `tune` writes."""
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        if drift:
            f.write(f'law = "{law}"\ndrift = {{ decay = {drift["decay"]!r}, um_per_v2 = {drift["um_per_v2"]!r} }}\n')
        f.write("".join(f"{k} = {v!r}\n" for k, v in params.items()))
        path = f.name
    out = subprocess.run([tt, "simulate", "--device", dev, "--params", path, "--reference", ref,
                          "--law", law, "--json"], capture_output=True, text=True)
    os.unlink(path)
    if out.returncode != 0:
        print(out.stderr[-400:], file=sys.stderr)
        return None
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", required=True)
    ap.add_argument("--crystals", nargs="+", required=True)
    ap.add_argument("--twintune", default="target/release/twintune")
    ap.add_argument("--out", default="target/robust-compare")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    rows = []
    for crystal in a.crystals:
        cname = os.path.splitext(os.path.basename(crystal))[0]
        for config in a.configs:
            name = os.path.splitext(os.path.basename(config))[0]
            d = os.path.join(a.out, cname, name)
            os.makedirs(d, exist_ok=True)
            log = open(os.path.join(d, "rig-sim.log"), "w")
            sim, port = start_sim(a.twintune, crystal, a.seed, log)
            dev = f"tcp://127.0.0.1:{port}"
            t0 = time.time()
            tune = subprocess.run([a.twintune, "tune", "--device", dev, "--config", config,
                                   "--out", os.path.join(d, "tune")], capture_output=True, text=True)
            wall = time.time() - t0
            if tune.returncode != 0:
                print(f"{cname} {name}: tune failed:\n{tune.stderr[-800:]}", file=sys.stderr)
                sim.kill()
                continue
            result = json.load(open(os.path.join(d, "tune", "result.json")))
            params = result["rig"]["final_params"]
            runs = {label: [] for label, _ in REFS}
            for _ in range(a.repeat):
                for label, ref in REFS:
                    # the re-runs run the law the controller was tuned for
                    r = simulate(a.twintune, dev, params, ref, result["optimize"].get("law", "paper"),
                                 result["optimize"].get("drift"))
                    if r:
                        runs[label].append(r)
            sim.kill()
            sim.wait()
            row = {"crystal": cname, "config": name, "tune_seconds": wall,
                   "optimize_seconds": result.get("seconds", {}).get("optimize"),
                   "feasible_on_model": result["optimize"].get("feasible"),
                   "refs": {}}
            for label, rs in runs.items():
                costs = [r["cost"] for r in rs]
                ratios = [r["events"] / max(r["iterations"], 1) for r in rs]
                ends = [r["plateau_end_error_um"] for r in rs]
                passes = sum(1 for e, q in zip(ends, ratios) if e < 0.5 and q <= 0.15)
                row["refs"][label] = {"mean_cost": sum(costs) / max(len(costs), 1),
                                      "event_ratio": sum(ratios) / max(len(ratios), 1),
                                      "max_plateau_end_um": max(ends) if ends else None,
                                      "passes": passes, "runs": len(rs)}
            rows.append(row)
            json.dump(rows, open(os.path.join(a.out, "summary.json"), "w"), indent=1)
            print(f"{cname} {name}: tune {wall:.0f} s (optimize {row['optimize_seconds']}), "
                  + ", ".join(f"{k}: J {v['mean_cost']:.0f} ev {v['event_ratio']:.3f} "
                              f"pe {v['max_plateau_end_um']:.2f} pass {v['passes']}/{v['runs']}"
                              for k, v in row["refs"].items()), flush=True)
    print()
    print("| crystal | config | optimize s | " + " | ".join(f"{l}: J, events, worst end, passes" for l, _ in REFS) + " |")
    print("|---|---|---|" + "---|" * len(REFS))
    for r in rows:
        cells = [f"{v['mean_cost']:.0f}, {v['event_ratio']:.3f}, {v['max_plateau_end_um']:.2f}, "
                 f"{v['passes']}/{v['runs']}" for v in r["refs"].values()]
        opt = r["optimize_seconds"]
        print(f"| {r['crystal']} | {r['config']} | {opt:.0f} | " + " | ".join(cells) + " |"
              if opt is not None else f"| {r['crystal']} | {r['config']} | - | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
