"""Tables one bench's rounds: every numeric figure of OUT/NAME.rK.json (nested keys joined
with '.', list items by index) with its min, median and max over the rounds. Standard library
only. Usage: python3 scripts/bench_summary.py NAME OUT ROUNDS MACHINE_FILE > OUT/NAME.md, where
MACHINE_FILE (Markdown) says what the machine was and did during the rounds."""

import json
import statistics
import sys


def leaves(value, path=""):
    """Yields (path, number) for every number under `value`."""
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield path, float(value)
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from leaves(v, f"{path}.{k}" if path else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from leaves(v, f"{path}[{i}]")


def fmt(x):
    if x == 0 or 1e-3 <= abs(x) < 1e7:
        return f"{x:.4g}"
    return f"{x:.3e}"


def main():
    name, out, rounds, machine = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    runs = []
    for k in range(1, rounds + 1):
        with open(f"{out}/{name}.r{k}.json") as f:
            runs.append(dict(leaves(json.load(f))))
    keys = list(dict.fromkeys(k for r in runs for k in r))
    print(f"# bench_{name}: {rounds} round(s), by `scripts/bench.sh`\n")
    with open(machine) as f:
        print(f.read())
    print(f"Each run's JSON is `{name}.rK.json` beside this file. A figure missing from a round (e.g.")
    print("`null`) is left out of its row.\n")
    print("| figure | min | median | max | rounds |")
    print("| --- | --- | --- | --- | --- |")
    for key in keys:
        vals = [r[key] for r in runs if key in r]
        print(f"| `{key}` | {fmt(min(vals))} | {fmt(statistics.median(vals))} | {fmt(max(vals))} | {len(vals)} |")


if __name__ == "__main__":
    main()
