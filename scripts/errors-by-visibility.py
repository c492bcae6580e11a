#!/usr/bin/env python3
"""Are a model's errors on hidden objects? Joins `handcount eval --predictions`
with the simulator's per-capture objects.csv and prints, per count, how often
the count is right, under and over, split by the number of views (of 4) in
which the least visible object of the capture shows at least 25 % of itself
(the simulator's HIDDEN_FRACTION).

    handcount eval --model M --data SET --predictions P.csv
    scripts/errors-by-visibility.py SET P.csv
"""
import collections
import csv
import sys

SEEN = 0.25  # share of an object's footprint that counts as seen in a view


def views_seen(capture_dir, count):
    """Views in which the least visible object of the capture is seen."""
    seen = collections.Counter()
    with open(f"{capture_dir}/objects.csv") as f:
        for row in csv.DictReader(f):
            if float(row["visible_fraction"]) >= SEEN:
                seen[int(row["object"])] += 1
    return min(seen[k] for k in range(count))


def main(root, predictions):
    table = collections.defaultdict(lambda: [0, 0, 0, 0])  # n, right, under, over
    with open(predictions) as f:
        for row in csv.DictReader(f):
            count, predicted = int(row["count"]), int(row["predicted"])
            if count == 0:
                continue
            cell = table[(count, views_seen(f"{root}/{row['capture']}", count))]
            cell[0] += 1
            cell[1] += predicted == count
            cell[2] += predicted < count
            cell[3] += predicted > count
    print("count  least visible object seen in N views  captures  right %  under %  over %")
    for (count, views), (n, right, under, over) in sorted(table.items()):
        print(f"{count:5}  {views:38}  {n:8}  {100 * right / n:7.0f}  {100 * under / n:7.0f}  {100 * over / n:6.0f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
