"""Tables of the report: the paper's published numbers, a small table model (ours beside the paper's), and its
Markdown / HTML rendering.

A `Table` has columns and rows; a row holds our cells (`Cell`: mean, std, n) and, when the row has a counterpart in
the paper, the paper's cells for the same columns. Tables whose rows carry paper values are rendered with two
sub-columns per column, "ours" and "paper"; rows without a counterpart show "–" under "paper". Rows are grouped
(`Row.group`), each group under a caption row that names where its numbers come from.

The paper's numbers are transcribed from crisp-drive.tex (Bench2Drive closed loop in CARLA, and the real-world AGV
table); ours come from crisp-bench in our simulator — the two are the same metrics on different benchmarks, never the
same experiment.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field

# ------------------------------------------------------------------------------------------------- table model


@dataclass
class Cell:
    """One number: mean, optional standard deviation, optional number of samples behind them."""

    mean: float | None
    std: float | None = None
    n: int | None = None
    scale: float = 1.0  # display multiplier (e.g. 100 for a fraction shown in %)

    def text(self, digits: int | None = None, with_n: bool = True) -> str:
        if self.mean is None or (isinstance(self.mean, float) and not math.isfinite(self.mean)):
            return "–"
        m = self.mean * self.scale
        s = None if self.std is None else self.std * self.scale
        d = digits if digits is not None else auto_digits(m)
        out = f"{m:.{d}f}"
        if s is not None and math.isfinite(s):
            out += f" ± {s:.{d}f}"
        if with_n and self.n is not None:
            out += f" (n={self.n})"
        return out


def auto_digits(v: float) -> int:
    """Two decimals, three for small magnitudes (0.524), one for large ones (192.3 stays 192.27 like the paper)."""
    a = abs(v)
    if a == 0:
        return 1
    if a < 1:
        return 3
    return 2


@dataclass
class Row:
    name: str
    cells: dict[str, Cell | None]
    paper: dict[str, Cell | None] | None = None  # the paper's numbers for this row, None: no counterpart
    group: str = ""
    note: str = ""  # per-row provenance (e.g. a FID extractor label)
    paper_only: bool = False  # a row of the paper's table without numbers of ours


@dataclass
class Table:
    key: str  # anchor id
    title: str
    columns: list[str]
    rows: list[Row]
    provenance: list[str] = field(default_factory=list)  # where every number comes from
    notes: list[str] = field(default_factory=list)
    paper_label: str | None = None  # e.g. "Table 1"
    digits: dict[str, int] = field(default_factory=dict)  # per-column decimals (default: auto_digits)

    @property
    def paired(self) -> bool:
        return any(r.paper is not None for r in self.rows if not r.paper_only)

    @property
    def has_notes(self) -> bool:
        return any(r.note for r in self.rows)

    @property
    def n_column(self) -> bool:
        """Show n once per row (a trailing column) when, in every row, all cells share one n."""
        if self.paired:
            return False
        seen = False
        for r in self.rows:
            src = (r.paper if r.paper_only else r.cells) or {}
            ns = {c.n for c in src.values() if isinstance(c, Cell) and c.mean is not None}
            if len(ns) > 1:
                return False
            seen = seen or bool(ns - {None})
        return seen


def row_n(r: Row) -> int | None:
    src = (r.paper if r.paper_only else r.cells) or {}
    ns = {c.n for c in src.values() if isinstance(c, Cell) and c.mean is not None}
    return next(iter(ns)) if len(ns) == 1 else None


def _cell_text(cell: Cell | str | None, digits: int | None, with_n: bool = True) -> str:
    if isinstance(cell, str):
        return cell
    return "–" if cell is None else cell.text(digits, with_n)


def _paper_header(t: Table) -> str:
    return f"paper {t.paper_label}" if t.paper_label else "paper"


# ------------------------------------------------------------------------------------------------- Markdown


def _md_escape(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def table_markdown(t: Table) -> str:
    head = ["row"]
    for c in t.columns:
        head += [f"{c} (ours)", f"{c} ({_paper_header(t)})"] if t.paired else [c]
    compact = t.n_column
    if compact:
        head.append("n")
    if t.has_notes:
        head.append("provenance")
    lines = ["| " + " | ".join(_md_escape(h) for h in head) + " |", "|" + "---|" * len(head)]
    group = None
    for r in t.rows:
        if r.group != group and r.group:
            lines.append("| " + " | ".join([f"**{_md_escape(r.group)}**"] + [""] * (len(head) - 1)) + " |")
        group = r.group
        vals = [_md_escape(r.name)]
        for c in t.columns:
            d = t.digits.get(c)
            if t.paired:
                vals.append("" if r.paper_only else _cell_text(r.cells.get(c), d))
                vals.append(_cell_text((r.paper or {}).get(c), d) if r.paper is not None else "–")
            else:
                src = r.paper if r.paper_only else r.cells
                vals.append(_md_escape(_cell_text((src or {}).get(c), d, with_n=not compact)))
        if compact:
            n = row_n(r)
            vals.append("–" if n is None else str(n))
        if t.has_notes:
            vals.append(_md_escape(r.note))
        lines.append("| " + " | ".join(vals) + " |")
    out = [f"**{_md_escape(t.title)}**", "", *lines, ""]
    for p in t.provenance:
        out.append(f"- provenance: {p}")
    for n in t.notes:
        out.append(f"- note: {n}")
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------------- HTML


def _h(s) -> str:
    return html.escape(str(s), quote=True)


def _cell_html(cell: Cell | str | None, digits: int | None, cls: str, with_n: bool = True) -> str:
    if isinstance(cell, str):
        return f'<td class="{cls} text">{_h(cell)}</td>'
    if cell is None or cell.mean is None:
        return f'<td class="{cls} na">–</td>'
    main = _h(cell.text(digits, with_n=False))
    n = f' <span class="n">n={cell.n}</span>' if (with_n and cell.n is not None) else ""
    return f'<td class="{cls}">{main}{n}</td>'


def table_html(t: Table) -> str:
    compact = t.n_column
    ncols = 1 + len(t.columns) * (2 if t.paired else 1) + int(t.has_notes) + int(compact)
    parts = [f'<table class="data" id="{_h(t.key)}-table">']
    if t.paired:
        parts.append("<thead><tr><th rowspan=\"2\">row</th>" + "".join(
            f'<th colspan="2">{_h(c)}</th>' for c in t.columns) +
            ('<th rowspan="2">provenance</th>' if t.has_notes else "") + "</tr><tr>" +
            "".join(f'<th class="ours">ours</th><th class="paper">{_h(_paper_header(t))}</th>' for _ in t.columns)
            + "</tr></thead>")
    else:
        parts.append("<thead><tr><th>row</th>" + "".join(f"<th>{_h(c)}</th>" for c in t.columns) +
                     ("<th>n</th>" if compact else "") + ("<th>provenance</th>" if t.has_notes else "") +
                     "</tr></thead>")
    parts.append("<tbody>")
    group = None
    for r in t.rows:
        if r.group != group and r.group:
            parts.append(f'<tr class="group"><td colspan="{ncols}">{_h(r.group)}</td></tr>')
        group = r.group
        cls = "paper-row" if r.paper_only else "ours-row"
        kind = "paper" if r.paper_only else "ours"
        tds = [f'<th scope="row">{_h(r.name)}</th>']
        for c in t.columns:
            d = t.digits.get(c)
            if t.paired:
                tds.append('<td class="ours na"></td>' if r.paper_only else _cell_html(r.cells.get(c), d, "ours"))
                tds.append(_cell_html((r.paper or {}).get(c), d, "paper") if r.paper is not None
                           else '<td class="paper na">–</td>')
            else:
                src = r.paper if r.paper_only else r.cells
                tds.append(_cell_html((src or {}).get(c), d, kind, with_n=not compact))
        if compact:
            n = row_n(r)
            tds.append(f'<td class="{kind} n">{"–" if n is None else n}</td>')
        if t.has_notes:
            tds.append(f'<td class="note">{_h(r.note)}</td>')
        parts.append(f'<tr class="{cls}">' + "".join(tds) + "</tr>")
    parts.append("</tbody></table>")
    prov = "".join(f"<li>{_h(p)}</li>" for p in t.provenance)
    notes = "".join(f"<li>{_h(n)}</li>" for n in t.notes)
    return (f'<div class="table-block" id="{_h(t.key)}"><p class="table-title">{_h(t.title)}</p>'
            f'<div class="scroll">{"".join(parts)}</div>'
            + (f'<ul class="provenance">{prov}</ul>' if prov else "")
            + (f'<ul class="notes">{notes}</ul>' if notes else "") + "</div>")


# ------------------------------------------------------------------------------------------------- the paper

PAPER_SOURCE = "crisp-drive.tex"
METRIC_COLUMNS = ("DS", "SR (%)", "DE", "Comf. (%)")
ABILITY_KEYS = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign", "mean")
ABILITY_COLUMNS = ("Merging", "Overtaking", "Emergency Brake", "Give Way", "Traffic Sign", "Mean")
PAPER_METHOD = "Crisp-Drive (Ours)"

# Table 1: method, condition, modality, DS, SR, DE, Comf. (mean, std) — Bench2Drive closed loop (CARLA).
PAPER_TABLE1: list[tuple[str, str, str, tuple, tuple, tuple, tuple]] = [
    ("UniAD-Base", "IL", "C", (45.81, 0.51), (16.36, 1.62), (129.21, 2.38), (43.58, 9.15)),
    ("Transfuser", "IL", "C&L", (63.58, 3.89), (36.52, 2.96), (88.78, 6.32), (22.96, 2.11)),
    ("Transfuser++", "IL", "C&L", (80.87, 0.95), (62.58, 1.02), (125.19, 5.21), (28.17, 3.22)),
    ("DriveMOE", "IL", "C", (74.22, 2.37), (48.64, 4.35), (175.96, 6.25), (15.31, 1.65)),
    ("GraphWorld", "IL", "C", (76.70, 5.21), (44.22, 3.65), (80.48, 4.63), (29.74, 2.85)),
    ("ORION", "IL", "C", (77.74, 3.85), (54.62, 2.57), (151.48, 6.86), (17.38, 2.98)),
    ("Iso-Dream++", "RL", "C", (44.54, 1.24), (16.71, 1.96), (170.21, 7.63), (48.64, 3.87)),
    ("World4Drive†", "RL", "C", (64.22, 1.56), (35.08, 2.56), (70.27, 4.85), (16.01, 2.31)),
    ("Epona†", "RL", "C", (69.23, 2.35), (48.25, 2.71), (171.26, 1.86), (43.58, 1.92)),
    ("Raw2Drive", "RL", "C", (71.36, 2.78), (50.24, 2.21), (214.17, 3.75), (22.42, 1.25)),
    ("WorldRFT†", "RL", "C", (67.35, 1.98), (48.45, 1.91), (151.26, 2.91), (39.56, 3.54)),
    ("EponaV2†", "RL", "C", (79.41, 2.95), (52.73, 2.56), (225.33, 3.42), (28.31, 2.35)),
    (PAPER_METHOD, "RL", "C", (84.12, 1.15), (63.21, 1.57), (192.27, 2.56), (49.51, 1.12)),
]

# Table 2: method, condition, modality, then (mean, std) for merging, overtaking, emergency brake, give way,
# traffic sign, mean.
PAPER_TABLE2: list[tuple] = [
    ("UniAD-Base", "IL", "C", (14.10, 1.31), (17.78, 1.65), (21.67, 2.36), (10.00, 0.00), (14.21, 2.45), (15.55, 1.63)),
    ("Transfuser", "IL", "C&L", (33.07, 3.56), (20.00, 0.00), (35.00, 1.00), (46.67, 4.68), (67.54, 5.87),
     (40.46, 2.89)),
    ("Transfuser++", "IL", "C&L", (41.37, 2.21), (59.62, 7.12), (71.42, 8.42), (50.00, 0.00), (68.23, 6.11),
     (58.13, 3.02)),
    ("DriveMOE", "IL", "C", (34.67, 2.84), (40.00, 2.00), (65.45, 4.23), (40.00, 1.00), (59.44, 4.36), (47.91, 3.94)),
    ("ORION", "IL", "C", (25.00, 2.51), (71.11, 4.36), (78.33, 5.12), (30.00, 0.00), (69.15, 5.92), (54.72, 3.56)),
    ("GraphWorld", "IL", "C", (42.85, 2.89), (32.57, 2.63), (49.09, 3.52), (50.00, 0.00), (67.16, 5.27),
     (48.33, 3.31)),
    ("World4Drive", "RL", "C", (27.38, 2.35), (18.42, 2.85), (35.82, 4.86), (50.00, 2.00), (54.23, 3.45),
     (37.17, 3.96)),
    ("Iso-Dream++", "RL", "C", (28.82, 2.65), (26.38, 3.68), (48.76, 4.12), (50.00, 5.00), (56.43, 5.20),
     (42.08, 3.05)),
    ("Epona†", "RL", "C", (27.13, 1.53), (9.33, 0.72), (20.00, 2.00), (20.00, 3.00), (15.43, 1.12), (14.73, 1.43)),
    ("Raw2Drive", "RL", "C", (43.35, 2.45), (51.11, 2.56), (60.00, 2.00), (50.00, 0.00), (62.26, 4.59),
     (53.34, 3.56)),
    ("WorldRFT†", "RL", "C", (39.27, 3.12), (46.22, 4.53), (65.00, 0.00), (40.00, 2.00), (56.23, 7.25),
     (49.34, 3.54)),
    ("EponaV2†", "RL", "C", (44.12, 1.72), (54.53, 3.67), (70.37, 2.76), (55.00, 5.00), (63.12, 2.54),
     (57.43, 5.23)),
    (PAPER_METHOD, "RL", "C", (45.22, 1.52), (65.00, 5.00), (80.00, 2.00), (65.00, 2.00), (70.00, 0.00),
     (65.04, 2.23)),
]

# Table 8: style-conditioned multi-ability results (same abilities as Table 2).
PAPER_TABLE8: dict[str, tuple] = {
    "conservative": ((38.12, 2.50), (45.00, 5.00), (80.00, 2.5), (65.00, 5.00), (72.00, 1.00), (60.02, 2.50)),
    "moderate": ((45.22, 1.52), (65.00, 5.00), (80.00, 2.00), (65.00, 2.00), (70.00, 0.00), (65.04, 2.23)),
    "aggressive": ((50.80, 3.00), (75.00, 5.00), (70.00, 3.00), (45.00, 5.00), (65.00, 4.00), (61.16, 2.10)),
}

# Table 10: real-world AGV evaluation, 20 trials per (scenario, style): success, collisions, min distance (m, mean,
# std), jerk (mean, std).
PAPER_TABLE10: dict[str, dict[str, tuple]] = {
    "Dynamic": {"conservative": (19, 1, (1.42, 0.18), (0.61, 0.09)), "moderate": (18, 1, (1.18, 0.21), (0.74, 0.12)),
                "aggressive": (17, 2, (0.93, 0.16), (0.91, 0.15))},
    "Static": {"conservative": (19, 0, (1.55, 0.16), (0.47, 0.07)), "moderate": (20, 0, (1.28, 0.19), (0.58, 0.09)),
               "aggressive": (18, 2, (1.02, 0.14), (0.72, 0.11))},
    "Turning": {"conservative": (18, 0, (1.26, 0.20), (0.55, 0.08)), "moderate": (19, 0, (1.09, 0.17), (0.68, 0.10)),
                "aggressive": (18, 1, (0.88, 0.15), (0.82, 0.13))},
}
PAPER_TRIALS = 20


def paper_table10_style(style: str) -> dict[str, Cell] | None:
    """The paper's real-world numbers of one style, over its three scenarios: success and collision rates (%), and
    the means of the per-scenario mean clearance and jerk (n = the 3 scenarios; std over them)."""
    rows = [PAPER_TABLE10[sc].get(style) for sc in PAPER_TABLE10]
    if any(r is None for r in rows):
        return None
    trials = PAPER_TRIALS * len(rows)

    def mean_std(vals):
        m = sum(vals) / len(vals)
        return m, math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals))

    dist = mean_std([r[2][0] for r in rows])
    jerk = mean_std([r[3][0] for r in rows])
    return {"success (%)": Cell(100.0 * sum(r[0] for r in rows) / trials, n=trials),
            "collisions (%)": Cell(100.0 * sum(r[1] for r in rows) / trials, n=trials),
            "min clearance (m)": Cell(dist[0], dist[1], n=len(rows)),
            "|jerk| (m/s³)": Cell(jerk[0], jerk[1], n=len(rows))}


def paper_table1_row(method: str = PAPER_METHOD) -> dict[str, Cell]:
    for name, _c, _m, *vals in PAPER_TABLE1:
        if name == method:
            return {col: Cell(*v) for col, v in zip(METRIC_COLUMNS, vals)}
    raise KeyError(method)


def paper_table2_row(method: str = PAPER_METHOD) -> dict[str, Cell]:
    for name, _c, _m, *vals in PAPER_TABLE2:
        if name == method:
            return {col: Cell(*v) for col, v in zip(ABILITY_COLUMNS, vals)}
    raise KeyError(method)


def paper_table8_row(style: str) -> dict[str, Cell] | None:
    vals = PAPER_TABLE8.get(style)
    return None if vals is None else {col: Cell(*v) for col, v in zip(ABILITY_COLUMNS, vals)}


def paper_rows_table1() -> list[Row]:
    return [Row(f"{name} — {cond}, {mod}", {}, {col: Cell(*v) for col, v in zip(METRIC_COLUMNS, vals)},
                group="paper Table 1 — Bench2Drive closed loop in CARLA (mean ± std over the paper's seeds)",
                paper_only=True)
            for name, cond, mod, *vals in PAPER_TABLE1]


def paper_rows_table2() -> list[Row]:
    return [Row(f"{name} — {cond}, {mod}", {}, {col: Cell(*v) for col, v in zip(ABILITY_COLUMNS, vals)},
                group="paper Table 2 — Bench2Drive multi-ability (CARLA)", paper_only=True)
            for name, cond, mod, *vals in PAPER_TABLE2]
