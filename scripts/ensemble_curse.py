#!/usr/bin/env python3
"""Is the simulated optimum's quiet the model's own error? Each model's GA
optimum (`twintune optimize`) run on every model and on the crystal: if the
other models (same data, other training seeds) predict far more events at
it than its own model does, the optimiser found that model's artefact.
RESULTS.md, "The model check inside the campaign".

  scripts/ensemble_curse.py --models m1.model m2.model m3.model \
      --crystal examples/crystal.toml [--seeds 0 1] [--out DIR]
"""
import argparse
import json
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TWINTUNE = os.environ.get("TWINTUNE", str(ROOT / "target/debug/twintune"))


def run(args):
    out = subprocess.run([TWINTUNE] + args, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--crystal", required=True)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--device-seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--out", default="ensemble-curse")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config = str(ROOT / "examples/optimize.toml")
    for i, m in enumerate(a.models):
        for seed in a.seeds:
            r = run(["optimize", "--model", m, "--algo", "ga", "--config", config,
                     "--seed", str(seed), "--json"])
            f = out / f"optimum_{i}_{seed}.toml"
            f.write_text("".join(f"{k} = {v}\n" for k, v in r["best_params"].items()))
            on = [run(["simulate", "--params", str(f), "--model", mm, "--json"]) for mm in a.models]
            dev = [run(["simulate", "--params", str(f), "--crystal", a.crystal, "--seed", str(s), "--json"])
                   for s in a.device_seeds]
            k = len(dev)
            print(json.dumps({
                "model": m, "seed": seed,
                "own": {"cost": on[i]["cost"], "events": on[i]["events"]},
                "others": [{"cost": x["cost"], "events": x["events"]} for j, x in enumerate(on) if j != i],
                "ensemble_mean_cost": sum(x["cost"] for x in on) / len(on),
                "device": {"cost": sum(d["cost"] for d in dev) / k,
                           "events": sum(d["events"] for d in dev) / k},
            }))


if __name__ == "__main__":
    main()
