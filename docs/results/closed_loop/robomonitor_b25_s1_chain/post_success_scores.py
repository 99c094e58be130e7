"""Shadow trials of a monitor (trials.jsonl): in the trials that reached success, the monitor's
p_fail and p_comp over the steps from the first success on (the hold at the goal), per task."""
import collections, json, sys
import numpy as np
for path in sys.argv[1:]:
    per = collections.defaultdict(lambda: collections.defaultdict(list))
    for line in open(path).read().splitlines()[1:]:
        r = json.loads(line)
        c = r.get("completed") or []
        if True not in c and 1 not in c: continue
        first = [bool(x) for x in c].index(True)
        pf, pc = np.asarray(r["p_fail"][first:]), np.asarray(r["p_comp"][first:])
        if not len(pf): continue
        d = per[r["task"]]
        d["max_p_fail"].append(pf.max()); d["mean_p_fail"].append(pf.mean()); d["max_p_comp"].append(pc.max())
        d["steps"].append(len(pf)); d["pfail_over_0.6"].append(float((pf >= 0.6).mean()))
    print(path)
    for task, d in per.items():
        print(f"  {task:22s} trials {len(d['steps']):3d}  steps after success (median) {np.median(d['steps']):5.1f}  "
              f"p_fail max (median) {np.median(d['max_p_fail']):.2f}  mean {np.mean(d['mean_p_fail']):.2f}  "
              f"share of steps p_fail>=0.6 {np.mean(d['pfail_over_0.6']):.2f}  p_comp max (median) {np.median(d['max_p_comp']):.2f}")
