"""Per-layout scores as a table: the ergonomic loss and its breakdown, the intersection rule and
the inside-the-room measure, computed in batches; plus the summary printed after scoring."""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd
import torch

from evalkit import collisions, ergonomics
from evalkit.layout import Layout, to_batch

COLUMNS = ("id", "ergo", "ergo_raw", "E_access", "E_book", "E_tv", "E_computer", "E_work",
           "collisions", "min_inside")  # fmt: skip


def score_table(layouts: Sequence[Layout], cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT, *,
                batch_size: int = 1024, device: torch.device | str | None = None) -> pd.DataFrame:  # fmt: skip
    """One row per layout with :data:`COLUMNS` (``E_*`` is NaN where the activity is impossible)."""
    rows: list[dict] = []
    with torch.no_grad():
        for start in range(0, len(layouts), batch_size):
            batch = to_batch(layouts[start : start + batch_size], device=device)
            recs = ergonomics.score(batch, cfg).records()
            rep = collisions.check(batch)
            counts = rep.count.tolist()
            min_in = rep.min_inside.double().tolist()
            for rec, n, m in zip(recs, counts, min_in, strict=True):
                rec["collisions"] = int(n)
                rec["min_inside"] = m
                rows.append(rec)
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    for col in COLUMNS[1:8]:
        df[col] = df[col].astype(float)
    return df


def write_scores(df: pd.DataFrame, path) -> None:
    """CSV with empty cells where an activity is impossible; written atomically."""
    from evalkit.io import atomic_write

    with atomic_write(path) as fh:
        df.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")


def read_scores(path) -> pd.DataFrame:
    """A run's ``scores.csv``, every column checked: each row names its layout, source, floor plan
    and variation; a bad cell is one line naming the file, its line and the column."""
    from evalkit.io import read_table

    kinds = {"id": "text", "source": "text", "floor_plan_id": "text", "variation": "int"}
    kinds |= {c: "float?" for c in COLUMNS[1:8]} | {"collisions": "int", "min_inside": "float"}
    return read_table(path, kinds, hint="written by `evalkit score RUN`")


def summary(df: pd.DataFrame, min_inside: float = collisions.MIN_INSIDE, gave_up=None) -> pd.DataFrame:
    """Mean with an 80 % confidence interval of the mean, and how often each measure applies.

    ``gave_up`` (one flag per row): layouts whose decoding gave up; they are left out of every
    ergonomic mean and counted in a row of their own.
    """
    out = []
    z = 1.2815515655446004  # two-sided 80 % normal quantile
    gave = pd.Series(False, index=df.index) if gave_up is None else pd.Series(list(gave_up), index=df.index, dtype=bool)
    complete = df[~gave]
    for col in ("ergo", "ergo_raw", "E_access", "E_book", "E_tv", "E_computer", "E_work"):
        vals = complete[col].dropna()
        n = len(vals)
        mean = float(vals.mean()) if n else math.nan
        half = z * float(vals.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
        out.append({"measure": col, "n": n, "mean": mean, "ci80_low": mean - half,
                    "ci80_high": mean + half, "share": n / max(len(complete), 1)})  # fmt: skip
    coll = (df["collisions"] > 0).astype(float)
    outside = (df["min_inside"] < min_inside).astype(float)
    for name, vals in (("with collisions", coll), (f"object < {min_inside:.0%} inside", outside)):
        share = float(vals.mean()) if len(vals) else math.nan
        out.append({"measure": name, "n": int(vals.sum()), "mean": share, "ci80_low": math.nan,
                    "ci80_high": math.nan, "share": share})  # fmt: skip
    if gave_up is not None:
        share = float(gave.mean()) if len(gave) else math.nan
        out.append({"measure": "gave up (not averaged)", "n": int(gave.sum()), "mean": share, "ci80_low": math.nan,
                    "ci80_high": math.nan, "share": share})  # fmt: skip
    return pd.DataFrame(out)


def format_summary(table: pd.DataFrame, title: str = "") -> str:
    """A fixed-width text table for the terminal."""
    lines = [title] if title else []
    lines.append(f"{'measure':<24}{'n':>7}{'mean':>10}{'80% CI':>22}{'share':>8}")
    for r in table.itertuples():
        ci = "" if math.isnan(r.ci80_low) else f"[{r.ci80_low:.3f}, {r.ci80_high:.3f}]"
        mean = "" if math.isnan(r.mean) else f"{r.mean:.3f}"
        lines.append(f"{r.measure:<24}{r.n:>7}{mean:>10}{ci:>22}{r.share:>8.1%}")
    return "\n".join(lines)
