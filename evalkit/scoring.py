"""Per-layout scores as a table: the ergonomic loss and its breakdown, the intersection rule and
the inside-the-room measure, computed in batches; plus the summary printed after scoring."""

from __future__ import annotations

import csv
import functools
import io
import math
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
import torch

from evalkit import collisions, ergonomics
from evalkit.layout import Layout, LayoutBatch, to_batch

COLUMNS = ("id", "ergo", "ergo_raw", "E_access", "E_book", "E_tv", "E_computer", "E_work",
           "collisions", "min_inside")  # fmt: skip


def score_table(layouts: Sequence[Layout], cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT, *,
                batch_size: int = 1024, device: torch.device | str | None = None) -> pd.DataFrame:  # fmt: skip
    """One row per layout with :data:`COLUMNS` (``E_*`` is NaN where the activity is impossible),
    in the order given; batched as :func:`score_columns` batches (the same values to the bit)."""
    order = _by_object_count([len(lay.objects) for lay in layouts])
    ordered = [layouts[i] for i in order.tolist()]
    batches = (to_batch(ordered[start : start + batch_size], device=device)
               for start in range(0, len(ordered), batch_size))  # fmt: skip
    return _in_order(score_batches(batches, cfg), order)


def score_columns(columns, cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT, *, batch_size: int = 1024,
                  device: torch.device | str | None = None) -> pd.DataFrame:  # fmt: skip
    """:func:`score_table` of a file read in bulk (:class:`evalkit.layout_bulk.LayoutColumns`),
    padded batch by batch without a Layout object in between.

    Layouts are batched with others of their object count, so a batch pads to its own largest
    layout rather than the file's (the pairwise parts cost the square of that); rows come back in
    the file's order."""
    order = _by_object_count(columns.object_counts())
    return _in_order(score_batches(columns.take(order).batches(batch_size, device=device), cfg), order)


def score_file(path, cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT, *, batch_size: int = 1024,
               workers: int = 1, out=None) -> tuple[pd.DataFrame, list[bool]]:  # fmt: skip
    """:func:`score_columns` of a ``.jsonl`` file, and each layout's ``gave_up`` flag, in the file's
    order. With ``workers`` > 1 a large file is cut into runs of whole lines, each read, checked and
    scored in a process of its own (:func:`evalkit.layout_bulk.map_parts`); every value is the one
    :func:`score_columns` gives for that layout in its part (its batch holds layouts of its part). A
    bad file raises its error before anything is returned or written.

    With ``out``, the table is also written there as :func:`write_scores` writes it, each part's
    rows formatted in the process that scored them."""
    from evalkit.layout_bulk import map_parts

    fn = functools.partial(_score_part, cfg=cfg, batch_size=batch_size, text=out is not None)
    parts, _ = map_parts(path, fn, workers)
    df = parts[0][0] if len(parts) == 1 else pd.concat([p[0] for p in parts], ignore_index=True)
    if out is not None:
        write_scores(df, out, rows=[p[2] for p in parts])
    return df, [g for p in parts for g in p[1]]


def _score_part(columns, *, cfg: ergonomics.ErgoConfig, batch_size: int,
                text: bool = False) -> tuple[pd.DataFrame, list[bool], str | None]:  # fmt: skip
    gave_up = [bool(meta.get("gave_up", False)) for meta in columns.metas]
    df = score_columns(columns, cfg, batch_size=batch_size)
    return df, gave_up, csv_rows(df) if text else None


def _by_object_count(counts) -> np.ndarray:
    """The order that batches layouts with others of their object count (stable)."""
    return np.argsort(np.asarray(counts, np.int64), kind="stable")


def _in_order(df: pd.DataFrame, order: np.ndarray) -> pd.DataFrame:
    """The rows of ``df``, made in ``order``, back in the original order."""
    back = np.empty_like(order)
    back[order] = np.arange(len(order))
    return df.iloc[back].reset_index(drop=True)


def score_batches(batches: Iterable[LayoutBatch], cfg: ergonomics.ErgoConfig = ergonomics.DEFAULT) -> pd.DataFrame:
    """The rows of :func:`score_table` for batches in order, built column by column."""
    cols: dict[str, list] = {c: [] for c in COLUMNS}
    with torch.no_grad():
        for batch in batches:
            res = ergonomics.score(batch, cfg)
            rep = collisions.check(batch)
            cols["id"].extend(batch.ids)
            cols["ergo"].append(_floats(res.ergo))
            cols["ergo_raw"].append(_floats(res.ergo_raw))
            for a in ergonomics.ACTIVITIES:
                cols[f"E_{a}"].append(np.where(res.possible[a].cpu().numpy(), _floats(res.terms[a]), np.nan))
            cols["collisions"].append(rep.count.cpu().numpy().astype(np.int64))
            cols["min_inside"].append(_floats(rep.min_inside))
    empty = {"collisions": np.zeros(0, np.int64)}
    data = {c: v if c == "id" else (np.concatenate(v) if v else empty.get(c, np.zeros(0))) for c, v in cols.items()}
    return pd.DataFrame(data, columns=list(COLUMNS))


def _floats(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def write_scores(df: pd.DataFrame, path, rows: Sequence[str | None] | None = None) -> None:
    """CSV with empty cells where an activity is impossible; written atomically. The bytes are
    pandas' ``to_csv(index=False, float_format="%.6g")``; columns of the kinds scores have (text,
    whole numbers, floats) are formatted here, a column of any other kind sends the table to pandas.
    ``rows``: the table's lines after the header, already formatted by :func:`csv_rows` in runs
    (parts of ``df`` in order); a None among them formats the whole table here."""
    from evalkit.io import atomic_write

    if rows is None or any(r is None for r in rows):
        rows = [csv_rows(df)]
    with atomic_write(path) as fh:
        if rows[0] is None:
            df.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
            return
        csv.writer(fh, lineterminator="\n").writerow([str(c) for c in df.columns])
        fh.writelines(rows)


def csv_rows(df: pd.DataFrame) -> str | None:
    """The lines :func:`write_scores` writes after the header for the rows of ``df``; None where a
    column is of a kind not formatted here."""
    cells = _csv_columns(df)
    if cells is None:
        return None
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(zip(*cells, strict=True))
    return buf.getvalue()


def _csv_columns(df: pd.DataFrame) -> list[list[str]] | None:
    """Each column's cells as pandas would write them, or None where a column is of a kind not
    handled here."""
    if not df.columns.is_unique or not all(isinstance(c, str) for c in df.columns) or len(df.columns) == 0:
        return None
    out = []
    for name in df.columns:
        col = df[name]
        numeric = isinstance(col.dtype, np.dtype)
        if numeric and col.dtype.kind == "f":
            out.append(["" if v != v else "%.6g" % v for v in col.tolist()])  # noqa: UP031 - pandas' own formatting
        elif numeric and col.dtype.kind in "iu":
            out.append([str(v) for v in col.tolist()])
        elif (col.dtype == object or isinstance(col.dtype, pd.StringDtype)) and all(type(v) is str for v in col):
            out.append(col.tolist())
        else:
            return None
    return out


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
