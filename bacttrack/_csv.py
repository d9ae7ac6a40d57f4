"""The CSV text of bacttrack's tables: pandas' bytes, built column by column.

``DataFrame.to_csv(index=False, float_format=CSV_FLOAT_FORMAT)`` formats every cell through
its generic writer; formatting whole columns with plain Python and joining the rows is
about 3x faster on a run's tables. Dtypes and values this writer does not handle go to
pandas chunk by chunk, so the text is the same either way.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import pandas as pd

__all__ = ["CSV_FLOAT_FORMAT", "CSV_CHUNK_ROWS", "csv_chunks", "csv_text"]

CSV_FLOAT_FORMAT = "%.6g"
_CSV_SPECIAL = (",", '"', "\n")  # what pandas quotes (it leaves a carriage return bare)


def _csv_field(text: str) -> str:
    """One field as pandas' writer quotes it (minimal quoting)."""
    if any(ch in text for ch in _CSV_SPECIAL):
        return '"' + text.replace('"', '""') + '"'
    return text


def _csv_column(col: pd.Series) -> list[str] | None:
    """The column's cells as ``DataFrame.to_csv(float_format=CSV_FLOAT_FORMAT)`` writes
    them, or None for a dtype this writer leaves to pandas."""
    dtype = col.dtype
    if isinstance(dtype, np.dtype):
        values = col.to_numpy()
        if dtype.kind == "f" and dtype.itemsize <= 8:
            # float32 widens exactly; pandas formats the same widened value
            fmt = CSV_FLOAT_FORMAT
            wide = values.astype(np.float64, copy=False)
            return ["" if v != v else fmt % v for v in wide.tolist()]
        if dtype.kind in "iu":
            return [str(v) for v in values.tolist()]
        if dtype.kind == "b":
            return ["True" if v else "False" for v in values.tolist()]
        if dtype.kind != "O":
            return None
    elif isinstance(dtype, pd.api.extensions.ExtensionDtype):
        if pd.api.types.is_integer_dtype(dtype):
            mask = col.isna().to_numpy()
            ints = col.to_numpy(dtype=np.int64, na_value=0).tolist()
            return ["" if m else str(v) for v, m in zip(ints, mask.tolist(), strict=True)]
        if not pd.api.types.is_string_dtype(dtype):
            return None
    # strings (object or string dtype): missing cells empty, the rest quoted as needed
    out = []
    for v in col.astype(object).tolist():
        if v is None or v is pd.NA or (isinstance(v, float) and v != v):
            out.append("")
        elif isinstance(v, str):
            out.append(_csv_field(v))
        else:
            return None
    return out


#: Rows formatted at once: the strings of a chunk (about 50 bytes per cell) stay small
#: whatever the table's length.
CSV_CHUNK_ROWS = 50_000


def _flat(df: pd.DataFrame) -> bool:
    return df.shape[1] > 1 and df.columns.is_unique and not isinstance(df.columns, pd.MultiIndex)


def _csv_rows(df: pd.DataFrame) -> str:
    """The data lines of ``df`` (no header) as pandas writes them; by pandas itself where a
    column's dtype or values are not ones this writer handles (the same bytes: every cell
    is formatted on its own)."""
    columns = [_csv_column(df[c]) for c in df.columns] if _flat(df) else [None]
    if any(c is None for c in columns):
        return df.to_csv(index=False, header=False, float_format=CSV_FLOAT_FORMAT)
    nl = os.linesep
    return "".join(",".join(r) + nl for r in zip(*columns, strict=True))


def csv_chunks(df: pd.DataFrame, *, rows: int = CSV_CHUNK_ROWS) -> Iterator[str]:
    """The text of ``df.to_csv(index=False, float_format=CSV_FLOAT_FORMAT)`` in pieces of
    up to ``rows`` lines, built column by column (3x faster than pandas' writer on the
    run's tables)."""
    if not _flat(df):
        yield df.to_csv(index=False, float_format=CSV_FLOAT_FORMAT)
        return
    yield ",".join(_csv_field(str(c)) for c in df.columns) + os.linesep
    for start in range(0, len(df), rows):
        yield _csv_rows(df.iloc[start : start + rows])


def csv_text(df: pd.DataFrame) -> str:
    """The whole text of :func:`csv_chunks`."""
    return "".join(csv_chunks(df))
