"""Markdown of an experiment table: our mean ± std (n) beside the paper's number, best of ours in bold."""

from __future__ import annotations


def _fmt(x: float | None, digits: int) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _digits(col: str) -> int:
    # FID / FVD of the project's extractor are O(0.1-1) (docs/openloop.md), not Inception's O(10-100)
    return 3 if col in ("Diversity", "NTA_IoU") or col.startswith(("FID", "FVD")) else \
        2 if col in ("Dist", "Jerk") else 1


def cell(v: dict, col: str) -> str:
    if v.get("mean") is None:
        return "–"
    d = _digits(col)
    s = _fmt(v["mean"], d)
    if v.get("std") is not None:
        s += f" ± {_fmt(v['std'], d)}"
    return s


def best_rows(doc: dict, col: str) -> set[str]:
    vals = [(r["name"], r["values"][col]["mean"]) for r in doc["rows"] if r["values"][col]["mean"] is not None]
    if len(vals) < 2 or len({v for _, v in vals}) == 1:
        return set()  # nothing to single out
    pick = max if doc["higher_is_better"][col] else min
    b = pick(v for _, v in vals)
    return {n for n, v in vals if v == b}


def table_markdown(doc: dict) -> str:
    cols = doc["columns"]
    heads = doc["column_headers"]
    arrows = {c: "↑" if doc["higher_is_better"][c] else "↓" for c in cols}
    lines = [f"# {doc['paper_label']}: {doc['title']} (crisp-bench)", ""]
    if not doc.get("complete"):
        lines += ["**Incomplete:** some rows have not been run yet.", ""]
    lines.append("| Setting | " + " | ".join(f"{heads[c]} {arrows[c]} (ours / paper)" for c in cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    best = {c: best_rows(doc, c) for c in cols}
    for r in doc["rows"]:
        cells = []
        for c in cols:
            ours = cell(r["values"][c], c)
            if r["name"] in best[c]:
                ours = f"**{ours}**"
            paper_digits = 1 if c.startswith(("FID", "FVD")) else _digits(c)  # the paper's Inception/I3D scale
            cells.append(f"{ours} / {_fmt(r['paper'].get(c), paper_digits)}")
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    verdicts = doc.get("verdicts") or {}
    if verdicts:
        ref = next(iter(verdicts.values()))["against"]
        lines += ["", f"Paired against **{ref}** (driving score, {ref} minus the row, per route and training seed; "
                  "docs/experiments.md \"A claim's verdict\"):", "",
                  "| row | difference ± SE over seeds | per seed | p (routes) | p (seeds) | verdict |",
                  "|---|---|---|---|---|---|"]
        for name, v in verdicts.items():
            se = "" if v["se"] != v["se"] else f" ± {v['se']:.1f}"  # NaN with one seed
            unit_p = "–" if v["unit_p"] is None else f"{v['unit_p']:.3f}"
            word = {"better": f"{ref} better", "worse": f"{ref} worse"}.get(v["verdict"], "not resolved")
            lines.append(f"| {name} | {v['mean']:+.1f}{se} ({v['seeds']} seeds, {v['units']} routes) | "
                         f"{', '.join(f'{x:+.1f}' for x in v['per_seed'])} | {unit_p} | {v['seed_p']:.3f} | "
                         f"**{word}** |")
    n = sorted({r["values"][c]["n"] for r in doc["rows"] for c in cols if r["values"][c]["n"]})
    lines += ["", f"n (training seeds measured per cell): {', '.join(map(str, n)) or '0'}", ""]
    lines += [f"- {note}" for note in doc.get("notes", [])]
    if doc.get("command"):
        lines += ["", "Made by:", "", "```", doc["command"], "```"]
    lines += ["", f"Written {doc.get('written', '')}.", ""]
    return "\n".join(lines)
