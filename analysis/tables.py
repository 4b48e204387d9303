"""The paper's Tables 2 (active) and 3 (passive): each run's best design beside the paper's.

For each run: the best design's variables by name, its peak |q1''| per road profile, f,
feasibility, generations, analyses (sum of new analyses), wall time (sum over generations;
the paper's column is CPU time on a 1998 workstation), status, seed and cache scope.
tables.md rounds to --digits significant digits; tables.csv (table, column, quantity, value)
holds the run log's values at full precision.
"""

import sys

from common import (
    load_runs,
    markdown,
    out_dir,
    paper_columns,
    parser,
    positive_int,
    profile_label,
    skip,
    write_csv,
    write_text,
)

from distga.model.params import ACTIVE_NAMES, PASSIVE_NAMES

TITLES = {"active": "Table 2: active suspension", "passive": "Table 3: passive suspension"}


def quantities(col: dict, names) -> list[tuple[str, object]]:
    q = [(n, col["design"].get(n)) for n in names]
    q += [(f"peak {profile_label(k)} [m/s^2]", v) for k, v in enumerate(col["peaks"])]
    q += [("f [m/s^2]", col["f"]), ("feasible", col["feasible"])]
    q += [("generations", col["generations"]), ("analyses", col["analyses"])]
    q += [("time [s] (paper: CPU)", col["wall_s"])]
    return q + [(k, col.get(k)) for k in ("status", "seed", "cache scope")]


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--digits", type=positive_int, default=6, help="significant digits in tables.md")
    args = p.parse_args()
    runs = load_runs(args.runs)
    for r in runs:
        if r.variant not in TITLES:
            skip(r, f"a {r.variant} problem, not the paper's suspension")
    if not any(r.variant in TITLES for r in runs):
        sys.exit("error: no run of the paper's suspension problem among the files given")
    out = out_dir(args.out)
    text, csv_rows = "", []
    for variant, names in (("active", ACTIVE_NAMES), ("passive", PASSIVE_NAMES)):
        cols = []
        for r in runs:
            if r.variant == variant:
                col = r.summary()
                col.update({"status": r.status, "seed": r.seed, "cache scope": r.scope})
                cols.append(col)
        if not cols:
            continue
        cols += paper_columns(variant)
        table = [quantities(c, names) for c in cols]
        order = list(dict.fromkeys(q for t in table for q, _ in t))  # every column's rows
        by_name = [dict(t) for t in table]
        rows = [[q] + [t.get(q) for t in by_name] for q in order]
        text += f"## {TITLES[variant]}\n\n"
        text += markdown(["quantity"] + [c["label"] for c in cols], rows, args.digits) + "\n"
        csv_rows += [[variant, c["label"], q, v] for c, t in zip(cols, table) for q, v in t]
    write_text(out / "tables.md", text)
    write_csv(out / "tables.csv", ["table", "column", "quantity", "value"], csv_rows)


if __name__ == "__main__":
    main()
