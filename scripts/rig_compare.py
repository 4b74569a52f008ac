#!/usr/bin/env python3
"""Summarise a scripts/rig_compare.sh run (also a partial one).

Reads OUT/meta.json, OUT/steps.jsonl and, per crystal, OUT/<crystal>/tune/result.json and
OUT/<crystal>/{continue,fresh}.jsonl (refine_peer.py's JSON lines). Prints a markdown table
per crystal and condition, then the totals and the targets; writes OUT/summary.json and
OUT/summary.md.

A re-run passes when plateau_end_um < 0.5 and events / iterations <= 0.25 (iterations: 1000,
`twintune simulate`'s default, which refine_peer.py uses).

usage: rig_compare.py OUT [--json FILE] [--iterations N] [--quiet]
"""
import argparse, glob, json, math, os, statistics, sys

PARAMS = ["twintune-refine", "start(sim optimum)", "optuna-tpe", "optuna-cmaes", "optuna-random"]
SHORT = {"twintune-refine": "J refine", "start(sim optimum)": "J start", "optuna-tpe": "J tpe",
         "optuna-cmaes": "J cmaes", "optuna-random": "J random"}
CONDS = ["continue", "fresh"]
PLATEAU_MAX_UM, EVENT_RATIO_MAX = 0.5, 0.25
# targets
T_RATIO_MEAN, T_PASS_FRAC, T_MEDIAN_EVENTS, T_HONEST = 0.9, 0.9, 0.10, 0.05


def load_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def load_lines(path):
    rows = []
    try:
        with open(path) as f:
            for line in f:
                line = line.strip()
                if line.startswith("{"):
                    try:
                        rows.append(json.loads(line))
                    except ValueError:
                        pass
    except OSError:
        pass
    return rows


def num(x):
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def rig_iterations(res):
    """model.samples + the sum of the rig trials' iterations, where result.json shows them.

    Returns (value, exact): exact False where the trials' iterations are estimated as
    rig.trials x rig.iterations (a result.json with the trial count only)."""
    rig, model = res.get("rig") or {}, res.get("model") or {}
    samples = num(model.get("samples")) or 0
    for key in ("rig_iterations", "total_iterations", "iterations_total"):
        for src in (rig.get("time") if isinstance(rig.get("time"), dict) else {}, rig, res):
            if num(src.get(key)) is not None:
                return int(src[key]), True
    trials = rig.get("trials")
    if isinstance(trials, list):
        its = [num(t.get("iterations")) or num((t.get("metrics") or {}).get("iterations")) or 0
               for t in trials if isinstance(t, dict)]
        return int(samples + sum(its)), True
    for key in ("trial_iterations",):
        v = rig.get(key)
        if isinstance(v, list):
            return int(samples + sum(num(x) or 0 for x in v)), True
        if num(v) is not None:
            return int(samples + v), True
    if num(trials) is not None and num(rig.get("iterations")) is not None:
        return int(samples + trials * rig["iterations"]), False
    return None, False


def rig_time(res):
    """rig.time for the table: hours at the paper's pace where it says so, else seconds, else raw."""
    v = (res.get("rig") or {}).get("time")
    if v is None or num(v) is not None:
        return v
    if isinstance(v, dict):
        if num(v.get("hours_at_paper_pace")) is not None:
            return f"{v['hours_at_paper_pace']:.1f} h"
        for k in ("total_s", "seconds_at_pace", "seconds"):
            if num(v.get(k)) is not None:
                return f"{v[k]:.0f} s"
    return v


def condition(rows, res, iterations):
    per = {r["params"]: r for r in rows if "params" in r}
    samplers = {r["sampler"]: r.get("best_trial_cost") for r in rows if "sampler" in r}
    c = {"complete": all(p in per for p in PARAMS), "mean_cost": {}, "best_trial_cost": samplers}
    for p, r in per.items():
        costs = [x for x in (r.get("repeat_costs") or []) if num(x) is not None]
        c["mean_cost"][p] = statistics.mean(costs) if costs else num(r.get("mean_cost"))
    ref, cma = c["mean_cost"].get("twintune-refine"), c["mean_cost"].get("optuna-cmaes")
    c["ratio_vs_cmaes"] = ref / cma if ref is not None and cma else None
    r = per.get("twintune-refine")
    if r:
        ev, pe = r.get("events") or [], r.get("plateau_end_um") or []
        ratios, passes = [], 0
        for e, p in zip(ev, pe):
            er = e / iterations if num(e) is not None else None
            if er is not None:
                ratios.append(er)
            passes += bool(er is not None and num(p) is not None and p < PLATEAU_MAX_UM and er <= EVENT_RATIO_MAX)
        c["passes"], c["reruns"] = passes, len(r.get("repeat_costs") or [])
        c["event_ratios"] = ratios
        c["median_event_ratio"] = statistics.median(ratios) if ratios else None
        c["plateau_end_um"] = pe
    fc = num(((res or {}).get("rig") or {}).get("final_cost"))
    c["final_cost"] = fc
    c["rerun_over_final"] = ref / fc if ref is not None and fc else None
    c["final_over_rerun"] = fc / ref if ref and fc is not None else None
    return c


def fmt(x, nd=0):
    if x is None:
        return "-"
    if isinstance(x, (dict, list)):
        return json.dumps(x, separators=(",", ":"))
    if isinstance(x, float) and nd == 0:
        return f"{x:.0f}"
    return f"{x:.{nd}f}" if isinstance(x, (int, float)) else str(x)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--json", help="summary JSON [OUT/summary.json]")
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--quiet", action="store_true", help="write the files, print nothing")
    a = ap.parse_args()
    meta = load_json(os.path.join(a.out, "meta.json")) or {}
    steps = load_lines(os.path.join(a.out, "steps.jsonl"))
    names = []
    for c in meta.get("crystals") or []:
        n = c[:-5] if c.endswith(".toml") else c
        n = n[len("examples/"):] if n.startswith("examples/") else n
        names.append(n.replace("/", "-"))
    names += sorted(os.path.basename(os.path.dirname(p)) for p in glob.glob(os.path.join(a.out, "*", "tune"))
                    if os.path.basename(os.path.dirname(p)) not in names)

    crystals, lines = {}, []
    P = lines.append
    P(f"# rig phase under the peer protocol: {a.out}\n")
    P(f"binary {meta.get('binary')} (sha256 {meta.get('binary_sha256_16')}, from {meta.get('source_binary')}, "
      f"built {meta.get('binary_mtime')}, git {meta.get('git_rev')} + {meta.get('git_dirty_files')} dirty files); "
      f"config {meta.get('config') or 'built-in'}, refine method {meta.get('refine_method')}; trials {meta.get('trials')}, width {meta.get('width')}, "
      f"repeat {meta.get('repeat')}, rig-sim seed {meta.get('seed')}\n")
    hdr = ["crystal", "cond"] + [SHORT[p] for p in PARAMS] + [
        "refine/cmaes", "passes", "med ev ratio", "rig.final_cost", "rerun/final", "rig.time", "rig iters",
        "tune s", "peer s"]
    P("| " + " | ".join(hdr) + " |")
    P("|" + "---|" * len(hdr))
    for n in names:
        res = load_json(os.path.join(a.out, n, "tune", "result.json"))
        st = {s["step"]: s for s in steps if s.get("crystal") == n}
        entry = {"tune": None, "conditions": {}, "steps": st}
        if res:
            its, exact = rig_iterations(res)
            entry["tune"] = {"final_cost": num((res.get("rig") or {}).get("final_cost")),
                             "validated_cost": num((res.get("rig") or {}).get("validated_cost")),
                             "trials": (res.get("rig") or {}).get("trials"),
                             "rig_time": (res.get("rig") or {}).get("time"), "rig_time_shown": rig_time(res),
                             "tune_confirm_passes": (res.get("rig") or {}).get("final_passes"),
                             "tune_confirm_runs": (res.get("rig") or {}).get("final_runs"),
                             "rig_iterations": its, "rig_iterations_exact": exact,
                             "seconds": res.get("seconds")}
        for cond in CONDS:
            rows = load_lines(os.path.join(a.out, n, f"{cond}.jsonl"))
            if not rows:
                continue
            c = condition(rows, res, a.iterations)
            entry["conditions"][cond] = c
            t = entry["tune"] or {}
            its = t.get("rig_iterations")
            cells = [n, cond + ("" if c["complete"] else " (partial)")]
            cells += [fmt(c["mean_cost"].get(p)) for p in PARAMS]
            cells += [fmt(c["ratio_vs_cmaes"], 3),
                      f"{c['passes']}/{c['reruns']}" if "passes" in c else "-",
                      fmt(c.get("median_event_ratio"), 3), fmt(c["final_cost"]), fmt(c["rerun_over_final"], 3),
                      fmt(t.get("rig_time_shown"), 1),
                      "-" if its is None else (str(its) if t.get("rig_iterations_exact") else f"~{its}"),
                      fmt((st.get("tune") or {}).get("seconds"), 1), fmt((st.get(cond) or {}).get("seconds"), 1)]
            P("| " + " | ".join(cells) + " |")
        if not entry["conditions"] and res:
            P(f"| {n} | (tune done, no peer data yet) |" + " |" * (len(hdr) - 2))
        crystals[n] = entry

    conds = [(n, k, c) for n, e in crystals.items() for k, c in e["conditions"].items() if c["complete"]]
    ratios = [c["ratio_vs_cmaes"] for _, _, c in conds if c["ratio_vs_cmaes"] is not None]
    worse = [f"{n}/{k}" for n, k, c in conds if c["ratio_vs_cmaes"] is not None and c["ratio_vs_cmaes"] > 1]
    pass_ok = [f"{n}/{k}" for n, k, c in conds if c.get("reruns") and c["passes"] >= T_PASS_FRAC * c["reruns"]]
    ev_ok = [f"{n}/{k}" for n, k, c in conds if c.get("median_event_ratio") is not None
             and c["median_event_ratio"] <= T_MEDIAN_EVENTS]
    devs = {f"{n}/{k}": c["final_over_rerun"] - 1 for n, k, c in conds if c.get("final_over_rerun") is not None}
    all_ev = [x for _, _, c in conds for x in c.get("event_ratios", [])]
    tot = {"conditions": len(conds),
           "ratio_vs_cmaes_mean": statistics.mean(ratios) if ratios else None,
           "ratio_vs_cmaes_max": max(ratios) if ratios else None,
           "worse_than_cmaes": worse,
           "passes": sum(c.get("passes", 0) for _, _, c in conds),
           "reruns": sum(c.get("reruns", 0) for _, _, c in conds),
           "median_event_ratio_all": statistics.median(all_ev) if all_ev else None,
           "final_over_rerun_minus_1": devs}
    n_c = len(conds)
    targets = {
        f"mean ratio vs CMA-ES <= {T_RATIO_MEAN}": (tot["ratio_vs_cmaes_mean"] is not None
                                                   and tot["ratio_vs_cmaes_mean"] <= T_RATIO_MEAN,
                                                   fmt(tot["ratio_vs_cmaes_mean"], 3)),
        "worse than CMA-ES in no condition": (n_c > 0 and not worse, f"worse in {len(worse)}/{n_c}"
                                              + (f": {', '.join(worse)}" if worse else "")),
        f">= {T_PASS_FRAC:.0%} of re-runs pass in each condition": (n_c > 0 and len(pass_ok) == n_c,
                                                                  f"{len(pass_ok)}/{n_c} conditions"),
        f"median event ratio <= {T_MEDIAN_EVENTS} in each condition": (n_c > 0 and len(ev_ok) == n_c,
                                                                      f"{len(ev_ok)}/{n_c} conditions, "
                                                                      f"all re-runs {fmt(tot['median_event_ratio_all'], 3)}"),
        f"abs(final_cost / re-run mean - 1) <= {T_HONEST:.0%} in each condition": (
            n_c > 0 and len(devs) == n_c and all(abs(d) <= T_HONEST for d in devs.values()),
            "max abs dev " + (f"{max(abs(d) for d in devs.values()):.1%}" if devs else "-")
            + f", within in {sum(abs(d) <= T_HONEST for d in devs.values())}/{n_c}"),
    }
    P("")
    P(f"## totals over {n_c} complete conditions\n")
    P("| mean refine/cmaes | max refine/cmaes | worse than CMA-ES | passes | median event ratio (all) |")
    P("|---|---|---|---|---|")
    P(f"| {fmt(tot['ratio_vs_cmaes_mean'], 3)} | {fmt(tot['ratio_vs_cmaes_max'], 3)} | {len(worse)}/{n_c} | "
      f"{tot['passes']}/{tot['reruns']} | {fmt(tot['median_event_ratio_all'], 3)} |")
    P("")
    P("| target | met | value |")
    P("|---|---|---|")
    for k, (ok, v) in targets.items():
        P(f"| {k} | {'yes' if ok else 'NO'} | {v} |")
    P(f"\nall targets met: {'yes' if n_c and all(ok for ok, _ in targets.values()) else 'NO'}")
    text = "\n".join(lines) + "\n"

    summary = {"out": a.out, "meta": meta, "crystals": crystals, "totals": tot,
               "targets": {k: {"met": ok, "value": v} for k, (ok, v) in targets.items()},
               "all_targets_met": bool(n_c and all(ok for ok, _ in targets.values()))}
    jpath = a.json or os.path.join(a.out, "summary.json")
    with open(jpath, "w") as f:
        json.dump(summary, f, indent=1)
    with open(os.path.join(a.out, "summary.md"), "w") as f:
        f.write(text)
    if not a.quiet:
        sys.stdout.write(text)
        print(f"wrote {jpath} and {os.path.join(a.out, 'summary.md')}")


if __name__ == "__main__":
    main()
