#!/usr/bin/env python3
"""The comparison table from scripts/compare.sh's runs, written into a
Markdown file between the lines `<!-- compare:begin -->` and
`<!-- compare:end -->` (the prose around them is kept).

    scripts/compare-table.py RUNS_DIR DOC.md "BUDGET"

RUNS_DIR holds SHAPE/METHOD-sSEED/ run folders with train.json and
eval-NAME.json beside each model. Per method, score and shape: accuracy and
RMSE (mean over seeds; with two or more seeds, the spread as +- half the
range), over- and under-count rates, training minutes, parameters and
multiply-accumulates per input. A cell of one seed is marked with *.
"""
import json
import pathlib
import sys

SHAPES = ["sphere", "cylinder", "cube"]
# Method folders in table order, with what the table calls them.
METHODS = [
    ("contrastive", "contrastive (SupCon + Fourier), ours"),
    ("cross-entropy", "same CNN, cross-entropy"),
    ("single-max", "contrastive, max over single views"),
    ("transformer-es", "transformer on 12x12 patches, error-sensitive loss"),
    ("transformer-ce", "transformer on 12x12 patches, cross-entropy"),
    ("density", "CSRNet-style density map"),
    ("detector", "YOLO-style detector"),
    ("tactile-supcon", "tactile alone, contrastive"),
    ("tactile-ce", "tactile alone, cross-entropy"),
    ("tactile-images", "tactile beside the images, cross-entropy"),
]
SCORES = {"prior": "", "max": ", max over views", "mass": ", all views / views per object"}


def runs(root, shape, method):
    return sorted((root / shape).glob(f"{method}-s*"))


def mean_spread(values):
    m = sum(values) / len(values)
    return m, (max(values) - min(values)) / 2


def cell(evals, key, scale=100.0, digits=1):
    values = [e[key] * scale for e in evals]
    m, spread = mean_spread(values)
    text = f"{m:.{digits}f}"
    if len(values) > 1:
        text += f" +- {spread:.{digits}f}"
    return text


def main():
    root, doc, budget = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
    tested = sorted({json.loads(p.read_text())["captures"] for p in root.glob("*/*/eval-*.json")})
    lines = [
        f"Budget per run: {budget} (the same simulated stream, seed 500, for every method); "
        f"test: {' / '.join(f'{n:,}' for n in tested)} fresh `--counts paper` captures per shape (seed 12). "
        "Accuracy % (RMSE); * one training seed.",
        "",
        "| method | " + " | ".join(SHAPES) + " | over / under-count % (" + ", ".join(SHAPES) + ") | box AP@0.5 (" + ", ".join(SHAPES) + ") | minutes (" + ", ".join(SHAPES) + ") | parameters | MACs per input |",
        "| --- | " + " | ".join("---" for _ in SHAPES) + " | --- | --- | --- | --- | --- |",
    ]
    for method, label in METHODS:
        names = sorted({p.stem[len("eval-"):] for s in SHAPES for r in runs(root, s, method) for p in r.glob("eval-*.json")})
        for name in names:
            cells, rates, aps, minutes, params, macs = [], [], [], [], None, None  # minutes: per shape
            for shape in SHAPES:
                folders = [r for r in runs(root, shape, method) if (r / f"eval-{name}.json").exists()]
                evals = [json.loads((r / f"eval-{name}.json").read_text()) for r in folders]
                if not evals:
                    cells.append("-")
                    rates.append("-")
                    aps.append("-")
                    minutes.append("-")
                    continue
                ap = [e["box_ap50"] for e in evals if "box_ap50" in e]
                aps.append(f"{sum(ap) / len(ap):.3f}" if ap else "-")
                star = "*" if len(evals) == 1 else ""
                cells.append(f"{cell(evals, 'accuracy')} ({cell(evals, 'rmse', 1.0, 3)}){star}")
                rates.append(f"{cell(evals, 'over_count_rate')} / {cell(evals, 'under_count_rate')}")
                shape_minutes = []
                for r in folders:
                    t = json.loads((r / "train.json").read_text())
                    shape_minutes.append(sum(e["seconds"] for e in t["report"]["history"] if not e.get("inherited")) / 60)
                    params = t.get("parameters", params)
                    macs = t.get("macs_per_input", macs)
                lo, hi = round(min(shape_minutes)), round(max(shape_minutes))
                minutes.append(f"{lo}" if lo == hi else f"{lo}-{hi}")
            if all(c == "-" for c in cells):
                continue
            mins = " / ".join(minutes)
            p = f"{params:,}" if params else "-"
            m = (f"{macs / 1e6:.1f} M" if macs >= 1e6 else f"{macs / 1e3:.0f} k") if macs else "-"
            box = "; ".join(aps) if any(a != "-" for a in aps) else "-"
            lines.append(f"| {label}{SCORES.get(name, ', ' + name)} | " + " | ".join(cells) + f" | {'; '.join(rates)} | {box} | {mins} | {p} | {m} |")
    lines.append("")
    lines.append("Confusion matrices: `confusion-NAME.png` in each run folder under the runs directory.")
    table = "\n".join(lines)
    text = doc.read_text()
    begin, end = "<!-- compare:begin -->", "<!-- compare:end -->"
    if begin not in text or end not in text:
        sys.exit(f"{doc}: no {begin} ... {end} lines to write the table between")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    doc.write_text(head + begin + "\n" + table + "\n" + end + tail)
    print(f"wrote the table into {doc}")


if __name__ == "__main__":
    main()
