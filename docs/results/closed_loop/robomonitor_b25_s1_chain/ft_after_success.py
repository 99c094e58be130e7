"""For each run's journal: every false recovery trigger, whether the simulator had already reported
success in that trial by then (the hold at the goal), and the steps since the first success."""
import collections, json, sys
for path in sys.argv[1:]:
    by = collections.Counter(); since = collections.defaultdict(list); first_ft = collections.Counter()
    for line in open(path).read().splitlines()[1:]:
        r = json.loads(line)
        if r.get("row") not in ("rmjax", "shadow") or "completed" not in r: continue
        c = r["completed"]
        first = c.index(True) if True in c else None
        for i, step in enumerate(r["false_alarms"]):
            after = first is not None and step >= first
            by[(r["task"], "after success" if after else "before success")] += 1
            if i == 0: first_ft[(r["task"], "after success" if after else "before success")] += 1
            if after: since[r["task"]].append(step - first)
    print(path)
    for task in ("pick-place", "peg-insert-side", "push", "button-press-topdown"):
        a, b = by[(task, "after success")], by[(task, "before success")]
        print(f"  {task:22s} false triggers {a + b:3d}: after success {a:3d} (first of a trial {first_ft[(task, 'after success')]}), "
              f"before {b:3d} (first {first_ft[(task, 'before success')]}); steps after success {sorted(since[task])}")
