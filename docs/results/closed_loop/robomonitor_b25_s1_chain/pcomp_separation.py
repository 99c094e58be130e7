"""Shadow trials in which the monitor never declares (`launch.closed_loop --completion_rule=never`,
trials.jsonl): per task, the largest p_comp of each completed and each failed trial, and the AUROC
of that score (a completed trial ranked above a failed one)."""
import collections, json, sys
import numpy as np
def auroc(pos, neg):
    pos, neg = np.asarray(pos), np.asarray(neg)
    return float(((pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean())) if len(pos) and len(neg) else float("nan")
for path in sys.argv[1:]:
    per = collections.defaultdict(lambda: ([], []))
    for line in open(path).read().splitlines()[1:]:
        r = json.loads(line)
        per[r["task"]][0 if r["success"] else 1].append(max(r["p_comp"]))
    per["all"] = tuple(sum((per[t][i] for t in list(per)), []) for i in (0, 1))
    print(path)
    for task, (ok, bad) in per.items():
        print(f"  {task:22s} completed {len(ok):3d} max p_comp median {np.median(ok):.3f}; not completed {len(bad):3d} median {np.median(bad):.3f}; AUROC {auroc(ok, bad):.2f}")
