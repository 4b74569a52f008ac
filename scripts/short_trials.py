#!/usr/bin/env python3
"""Do shorter trials rank controllers as full-length ones do?

Draws N candidates uniformly in a box of +-WIDTH of Lambda around CENTER (a
result.json's simulated optimum, or examples/params.toml's P[0]), runs each
on a device or a crystal twice at full length (two noise seeds / two turns
on the device) and once at SHORT iterations, and prints Spearman's rank
correlation between the two full runs (the noise ceiling) and between the
short run (scaled to full length) and a full run. Shorter trials rank the
same when the second is as high as the first.

usage: short_trials.py TWINTUNE (--device URL | --crystal FILE) [--center RESULT_JSON]
                       [--n 40] [--full 1000] [--short 400] [--width 0.1] [--seed 1]
"""
import argparse, json, os, random, subprocess, sys, tempfile

LAMBDA = {"kp_c": (0, 10), "ki_c": (0, 600), "kp_e": (0, 10), "ki_e": (0, 400),
          "eps_c": (0, 5), "eps_e": (0, 5), "sigma_c": (0, 0.5), "sigma_e": (0, 0.5)}
P0 = {"kp_c": 1.8, "ki_c": 266.78, "kp_e": 2.075, "ki_e": 22.165,
      "eps_c": 0.66, "eps_e": 0.43, "sigma_c": 0.0, "sigma_e": 0.0}


def ranks(v):
    order = sorted(range(len(v)), key=lambda i: v[i])
    r = [0.0] * len(v)
    for k, i in enumerate(order):
        r[i] = float(k)
    return r


def spearman(a, b):
    ra, rb = ranks(a), ranks(b)
    n = len(a)
    ma, mb = sum(ra) / n, sum(rb) / n
    cov = sum((x - ma) * (y - mb) for x, y in zip(ra, rb))
    va = sum((x - ma) ** 2 for x in ra) ** 0.5
    vb = sum((y - mb) ** 2 for y in rb) ** 0.5
    return cov / (va * vb)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("twintune")
    ap.add_argument("--device")
    ap.add_argument("--crystal")
    ap.add_argument("--center")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--full", type=int, default=1000)
    ap.add_argument("--short", type=int, default=400)
    ap.add_argument("--width", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    if not (a.device or a.crystal):
        sys.exit("give --device URL or --crystal FILE")
    center = P0
    if a.center:
        center = json.load(open(a.center))["optimize"]["best_params"]
    rng = random.Random(a.seed)
    tmp = tempfile.mkdtemp()
    plant = ["--device", a.device] if a.device else ["--crystal", a.crystal]

    def run(p, iterations, seed):
        f = os.path.join(tmp, "p.toml")
        with open(f, "w") as fh:
            fh.write("".join(f"{k} = {v!r}\n" for k, v in p.items()))
        out = subprocess.run([a.twintune, "simulate", *plant, "--params", f, "--json",
                              "--iterations", str(iterations), "--seed", str(seed)],
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout)["cost"]

    cands = []
    for _ in range(a.n):
        p = {}
        for k, (lo, hi) in LAMBDA.items():
            w = a.width * (hi - lo)
            p[k] = min(hi, max(lo, center[k] + rng.uniform(-w, w)))
        cands.append(p)
    full_a, full_b, short = [], [], []
    # interleaved turns, as on a rig whose state carries over
    for i, p in enumerate(cands):
        full_a.append(run(p, a.full, 3 * i + 1))
    for i, p in enumerate(cands):
        short.append(run(p, a.short, 3 * i + 2) * a.full / a.short)
    for i, p in enumerate(cands):
        full_b.append(run(p, a.full, 3 * i + 3))
    out = {"n": a.n, "full": a.full, "short": a.short,
           "spearman_full_full": round(spearman(full_a, full_b), 3),
           "spearman_short_full": round(spearman(short, full_b), 3),
           "spearman_short_fullmean": round(spearman(short, [(x + y) / 2 for x, y in zip(full_a, full_b)]), 3),
           "best_of_full_a_in_full_b_rank": ranks(full_b)[min(range(a.n), key=lambda i: full_a[i])],
           "best_of_short_in_full_b_rank": ranks(full_b)[min(range(a.n), key=lambda i: short[i])]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
