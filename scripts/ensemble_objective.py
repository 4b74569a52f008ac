#!/usr/bin/env python3
"""Does scoring candidates by the mean over an ensemble give a better
controller on the crystal? Per crystal: one dataset, K models (training
seeds), each model's GA optimum and the ensemble's GA optima, every optimum
re-run on the crystal (noise seeds). RESULTS.md, "An ensemble objective".

  scripts/ensemble_objective.py --crystal examples/crystal.toml \
      [--members 3 | --member-args plain gate 'relays 16'] \
      [--ga-seeds 0 1 2] [--device-seeds 1 2 3] [--out DIR]
"""
import argparse
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TWINTUNE = os.environ.get("TWINTUNE", str(ROOT / "target/debug/twintune"))


def run(args, parse=True):
    out = subprocess.run([TWINTUNE] + args, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"twintune {' '.join(args)} failed: {out.stderr}")
    return json.loads(out.stdout) if parse else None


def on_crystal(params, crystal, seeds):
    runs = [run(["simulate", "--params", str(params), "--crystal", crystal,
                 "--seed", str(s), "--json"]) for s in seeds]
    return (statistics.mean(r["cost"] for r in runs),
            statistics.mean(r["events"] for r in runs))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--crystal", required=True)
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--member-args", nargs="+", default=None,
                    help="per member, extra `model train` flags without their dashes (one quoted "
                         "string each, 'plain' for none): members built differently, e.g. "
                         "plain gate 'relays 16'")
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--ga-seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--device-seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--out", default="ensemble-objective")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config = str(ROOT / "examples/optimize.toml")
    data = out / "d.csv"
    if not data.exists():
        run(["dataset", "collect", "--crystal", a.crystal, "--samples", str(a.samples),
             "--seed", "1", "--design", "rests", "--out", str(data)], parse=False)
    def flags_of(text):
        words = [] if text == "plain" else text.split()
        return " ".join(w if w.replace(".", "").isdigit() else "--" + w for w in words)

    extra = [flags_of(t) for t in a.member_args] if a.member_args else [""] * a.members
    models = []
    for k, flags in enumerate(extra):
        m = out / f"m{k}.model"
        if not m.exists():
            run(["model", "train", "--data", str(data), "--seed", str(k + 1),
                 "--out", str(m), *flags.split()], parse=False)
        models.append(str(m))
    ens = out / "ens.model"
    if not ens.exists():
        run(["model", "ensemble", *models, "--out", str(ens)], parse=False)

    def optimum(model, seed, tag):
        t0 = time.time()
        r = run(["optimize", "--model", model, "--algo", "ga", "--config", config,
                 "--seed", str(seed), "--json"])
        secs = time.time() - t0
        f = out / f"optimum_{tag}_{seed}.toml"
        f.write_text("".join(f"{k} = {v}\n" for k, v in r["best_params"].items()))
        cost, events = on_crystal(f, a.crystal, a.device_seeds)
        row = {"crystal": a.crystal, "objective": tag, "ga_seed": seed,
               "model_cost": r["best_cost"], "crystal_cost": cost,
               "crystal_events": events, "optimize_s": round(secs, 1)}
        print(json.dumps(row), flush=True)
        return row

    rows = []
    for k, m in enumerate(models):
        rows.append(optimum(m, a.ga_seeds[0], f"single{k}"))
    for s in a.ga_seeds:
        rows.append(optimum(str(ens), s, "ensemble"))
    single = [r["crystal_cost"] for r in rows if r["objective"] != "ensemble"]
    ensemble = [r["crystal_cost"] for r in rows if r["objective"] == "ensemble"]
    print(json.dumps({"crystal": a.crystal,
                      "single_mean": statistics.mean(single),
                      "single_spread": max(single) / min(single),
                      "ensemble_mean": statistics.mean(ensemble),
                      "ensemble_spread": max(ensemble) / min(ensemble),
                      "ratio": statistics.mean(ensemble) / statistics.mean(single)}))


if __name__ == "__main__":
    main()
