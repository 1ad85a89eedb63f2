"""Print the Markdown tables of docs/reproduction.md from sweep result directories.

Usage: python benchmarks/reproduction_tables.py ROOT
where ROOT holds NAME-quick-free/ and NAME-quick-reserved/ (and *-medium-*/) directories
written by `skylanes experiment`. Every number in the report's tables comes from here.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd

KEYS = {
    "groups": ["rate", "groups", "group_size"],
    "delivery": ["rate", "warehouses", "chargers", "algorithm"],
}


def table(df: pd.DataFrame) -> str:
    keys = [k for k in KEYS[str(df["workload"].iloc[0])] if df[k].nunique() > 1]
    delay = (
        "mean_delay_to_client_s" if (df["workload"] == "delivery").any() else "mean_tour_delay_s"
    )
    g = df.groupby([*keys, "hover"])
    out = g.agg(
        runs=("run_id", "count"),
        requests=("requests", "mean"),
        admission_pct=("admission_ratio", lambda s: 100 * s.mean()),
        admission_std=("admission_ratio", lambda s: 100 * s.std()),
        delay_s=(delay, "mean"),
        plan_s=("plan_seconds_total", "mean"),
        violations=("violations", "mean"),
        violations_with_hover=("violations_with_hover", "mean"),
    ).reset_index()
    out = out.pivot_table(
        index=keys,
        columns="hover",
        values=["admission_pct", "delay_s", "plan_s", "violations"],
    )
    out.columns = [f"{a} {b}" for a, b in out.columns]
    return markdown(out.round(1).reset_index())


def markdown(df: pd.DataFrame) -> str:
    def cell(v: object) -> str:
        if isinstance(v, int) and not isinstance(v, bool):
            return f"{v:,}"
        if isinstance(v, float):
            return "" if v != v else f"{v:,.1f}"
        return str(v)

    lines = ["| " + " | ".join(map(str, df.columns)) + " |"]
    lines.append("|" + "|".join("---:" for _ in df.columns) + "|")
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def violations(base: Path) -> str:
    rows = []
    for d in sorted(base.glob("fig*-*")):
        if not (d / "results.parquet").is_file():
            continue
        df = pd.read_parquet(d / "results.parquet")
        rows.append(
            {
                "sweep": d.name,
                "runs": len(df),
                "runs with violations": int((df["violations"] > 0).sum()),
                "violations (pair-steps)": int(df["violations"].sum()),
                "of them with a hovering drone": int(df["violations_with_hover"].sum()),
                "min separation m": float(df["min_separation_m"].min()),
                "admitted": int(df["admitted"].sum()),
                "kinematics ok": bool(df["kinematics_ok"].all()),
            }
        )
    return markdown(pd.DataFrame(rows))


def main(root: str) -> None:
    base = Path(root)
    names = sorted({p.name.rsplit("-", 1)[0] for p in base.iterdir() if p.is_dir()})
    for name in names:
        frames = [
            pd.read_parquet(d / "results.parquet")
            for d in sorted(base.glob(f"{name}-*"))
            if (d / "results.parquet").is_file()
        ]
        if not frames:
            continue
        df = pd.concat(frames, ignore_index=True)
        print(f"## {name}: {len(df)} runs")
        for d in sorted(base.glob(f"{name}-*.json")):
            text = d.read_text().strip()
            if not text:
                continue  # still running
            info = json.loads(text)
            print(f"- {d.stem}: {info['executed']} runs in {info['seconds']:.0f} s")
        print()
        print(table(df))
        print()

    print("## separation")
    print()
    print(violations(base))


if __name__ == "__main__":
    main(sys.argv[1])
