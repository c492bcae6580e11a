#!/usr/bin/env python3
"""Are a model's errors on hidden objects? Joins `handcount eval --predictions`
with the simulator's per-capture objects.csv and prints, per count, how often
the count is right, under and over, split by the number of views (of 4) in
which the least visible object of the capture shows at least 25 % of itself
(the simulator's HIDDEN_FRACTION), or with `--by mean`, by the mean number of
views an object of the capture shows in (rounded to a half): does the model
count objects, or objects seen in a view?

    handcount eval --model M --data SET --predictions P.csv
    scripts/errors-by-visibility.py SET P.csv [--by least|mean]
"""
import argparse
import collections
import csv

SEEN = 0.25  # share of an object's footprint that counts as seen in a view


def views_seen(capture_dir, count):
    """Views in which each object of the capture is seen."""
    seen = collections.Counter()
    with open(f"{capture_dir}/objects.csv") as f:
        for row in csv.DictReader(f):
            if float(row["visible_fraction"]) >= SEEN:
                seen[int(row["object"])] += 1
    return [seen[k] for k in range(count)]


def main(root, predictions, by):
    table = collections.defaultdict(lambda: [0, 0, 0, 0])  # n, right, under, over
    with open(predictions) as f:
        for row in csv.DictReader(f):
            count, predicted = int(row["count"]), int(row["predicted"])
            if count == 0:
                continue
            seen = views_seen(f"{root}/{row['capture']}", count)
            key = min(seen) if by == "least" else round(2 * sum(seen) / count) / 2
            cell = table[(count, key)]
            cell[0] += 1
            cell[1] += predicted == count
            cell[2] += predicted < count
            cell[3] += predicted > count
    what = "least visible object seen in N views" if by == "least" else "views per object (mean, to 0.5)"
    print(f"count  {what:38}  captures  right %  under %  over %")
    for (count, views), (n, right, under, over) in sorted(table.items()):
        print(f"{count:5}  {views:38}  {n:8}  {100 * right / n:7.0f}  {100 * under / n:7.0f}  {100 * over / n:6.0f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("set", help="the simulated set's folder (with each capture's objects.csv)")
    parser.add_argument("predictions", help="the CSV of `handcount eval --predictions`")
    parser.add_argument("--by", choices=("least", "mean"), default="least",
                        help="split by the least visible object's views (default) or the mean views per object")
    args = parser.parse_args()
    main(args.set, args.predictions, args.by)
