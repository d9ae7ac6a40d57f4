"""bacttrack._io.csv_text: the same bytes as pandas' ``to_csv``, faster."""

import numpy as np
import pandas as pd
import pytest

from bacttrack._csv import CSV_FLOAT_FORMAT, csv_chunks, csv_text
from bacttrack._io import write_csv


def _pandas(df: pd.DataFrame) -> str:
    return df.to_csv(index=False, float_format=CSV_FLOAT_FORMAT)


def test_tricky_values_match_pandas():
    df = pd.DataFrame(
        {
            "x_um": [1.5, np.nan, np.inf, -0.0, 3.0, 1e-7, 123456789.0],
            "green_track_id": pd.array([1, None, 3, 4, 5, 6, 7], dtype="Int64"),
            "flag": [True, False, True, False, True, False, True],
            "note": ["x", "y,z", 'q"u', "new\nline", None, "", " sp"],
            "frame": np.arange(7),
            "mode": pd.Series(["push", "pull", "wr\rap", "unknown", None, "x", ""], dtype="string"),
            "small": np.arange(7, dtype=np.uint8),
            "wide": [-np.inf, 1e300, 5e-324, 0.1, 2.5e-5, 99999.95, 1234567.0],
        }
    )
    assert csv_text(df) == _pandas(df)


def test_random_floats_match_pandas():
    rng = np.random.default_rng(3)
    v = rng.standard_normal(5000) * 10.0 ** rng.integers(-12, 12, 5000)
    v[rng.random(5000) < 0.1] = np.nan
    df = pd.DataFrame({"a": v, "b": -v, "i": rng.integers(-(10**12), 10**12, 5000)})
    assert csv_text(df) == _pandas(df)


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_random_narrow_floats_match_pandas(dtype):
    # the detections' snr is float32: it must take the fast path and give pandas' bytes
    rng = np.random.default_rng(4)
    v = rng.standard_normal(5000) * 10.0 ** rng.integers(-40, 38, 5000)
    v[rng.random(5000) < 0.1] = np.nan
    v[:4] = [np.inf, -np.inf, 1e-45, -0.0]
    with np.errstate(over="ignore"):
        df = pd.DataFrame({"a": v.astype(dtype), "i": np.arange(5000)})
    assert csv_text(df) == _pandas(df)


@pytest.mark.parametrize(
    "df",
    [
        pd.DataFrame({"a": pd.Series([], dtype=float), "b": pd.Series([], dtype="Int64")}),
        pd.DataFrame({"only": [1.0, np.nan]}),  # one column: pandas quotes an empty row
        pd.DataFrame([[1, 2]], columns=["a", "a"]),
        pd.DataFrame({"c": pd.Categorical(["a", "b"]), "d": [1, 2]}),
        pd.DataFrame({"o": ["a", 1.5], "d": [1, 2]}),
        pd.DataFrame({"f32": np.array([0.1, 2.5], np.float32), "d": [1, 2]}),
        pd.DataFrame({"t": pd.to_datetime(["2026-12-17", None]), "d": [1, 2]}),
    ],
)
def test_other_shapes_and_dtypes_match_pandas(df):
    assert csv_text(df) == _pandas(df)


def test_write_csv_writes_the_same_bytes(tmp_path):
    df = pd.DataFrame({"cell_id": [0, 1], "x_um": [1.23456789, np.nan], "mode": ["push", None]})
    write_csv(df, tmp_path / "t.csv")
    assert (tmp_path / "t.csv").read_bytes() == _pandas(df).encode()


def test_chunks_join_to_pandas_text_also_when_one_chunk_falls_back():
    rng = np.random.default_rng(5)
    n = 50
    note = np.array(["a", "b,c", 'd"e'] * 17, dtype=object)[:n]
    note[23] = 2.5  # one chunk's object column holds a float: that chunk goes to pandas
    df = pd.DataFrame({"x": rng.standard_normal(n), "note": note, "i": np.arange(n)})
    parts = list(csv_chunks(df, rows=7))
    assert len(parts) == 1 + 8  # the header, then ceil(50 / 7) chunks
    assert "".join(parts) == _pandas(df)
