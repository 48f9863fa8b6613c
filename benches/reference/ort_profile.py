"""Two ONNX Runtime profiles of the same model side by side, per operator type.

`miles-perception --ort-profile P bench --compare` writes the service's profile (P_<time>.json)
and Python's (P-python_<time>.json) for the same file, threads and input. This prints each
one's median `model_run`, and per operator type the kernel time per run on both sides with
their ratio, largest first: where a gap between the two runtimes sits.

  python benches/reference/ort_profile.py out/prof_*.json out/prof-python_*.json
"""

import argparse
import json
import statistics
from collections import defaultdict


def summary(path):
    """(median model_run ms, runs, {op type: kernel ms per run}) of one profile."""
    with open(path) as f:
        events = json.load(f)
    runs = [e["dur"] / 1e3 for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    if not runs:
        raise SystemExit(f"{path}: no model_run events (is it an ONNX Runtime profile?)")
    ops = defaultdict(float)
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            ops[e.get("args", {}).get("op_name", "?")] += e["dur"] / 1e3
    return statistics.median(runs), len(runs), {k: v / len(runs) for k, v in ops.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="the first profile (the service's)")
    ap.add_argument("b", help="the second profile (Python's)")
    ap.add_argument("--labels", nargs=2, default=["service", "python"])
    a = ap.parse_args()
    (ra, na, oa), (rb, nb, ob) = summary(a.a), summary(a.b)
    la, lb = a.labels
    print(f"model_run median: {la} {ra:.2f} ms ({na} runs), {lb} {rb:.2f} ms ({nb} runs), ratio {ra / rb:.2f}")
    print(f"kernel time per run: {la} {sum(oa.values()):.2f} ms, {lb} {sum(ob.values()):.2f} ms")
    print(f"\n| operator | {la} ms/run | {lb} ms/run | ratio |")
    print("|---|---|---|---|")
    for op in sorted(set(oa) | set(ob), key=lambda k: -max(oa.get(k, 0), ob.get(k, 0))):
        x, y = oa.get(op, 0.0), ob.get(op, 0.0)
        print(f"| {op} | {x:.3f} | {y:.3f} | {x / y if y else float('inf'):.2f} |")


if __name__ == "__main__":
    main()
