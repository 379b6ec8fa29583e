"""Force traces as pandas DataFrames, and a plot of one.

A trace is the CSV the daemon records during a pass (docs/api.md, "Trace
CSV"): one row per decimated sample. Its column names carry their units
(``t_s``, ``x_mm``, ``fx_n``, ``*_uv``); :func:`to_dataframe` keeps those
names and also states each unit in ``df.attrs["units"]``. The trace's
sidecar (``trace.json``: calibration, sample rate, decimation, tare, device
time of ``t_s = 0``) is in ``df.attrs["sidecar"]``, its keys also directly
in ``df.attrs``.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING, Any

import pandas as pd

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes

#: Units of the trace columns, by name (docs/api.md, "Trace CSV").
UNITS: dict[str, str] = {
    "t_s": "s",
    "x_mm": "mm",
    "fx_n": "N",
    "fz_n": "N",
    "normal_left_uv": "µV",
    "normal_right_uv": "µV",
    "shear_left_uv": "µV",
    "shear_right_uv": "µV",
    "position": "1",
}

#: What each column is, for plot labels and ``df.attrs["descriptions"]``.
DESCRIPTIONS: dict[str, str] = {
    "t_s": "device time since recording started",
    "x_mm": "carriage position",
    "fx_n": "shear force, positive against the direction of travel",
    "fz_n": "normal force, positive when the powder pushes the blade up",
    "normal_left_uv": "left normal bridge after the tare",
    "normal_right_uv": "right normal bridge after the tare",
    "shear_left_uv": "left shear bridge after the tare",
    "shear_right_uv": "right shear bridge after the tare",
    "position": "load position along the blade, -1 left flexure ... +1 right (empty: not placed)",
}


def unit_of(column: str) -> str:
    """The unit of a trace column: from the table, else from its suffix."""
    if column in UNITS:
        return UNITS[column]
    for suffix, unit in (("_s", "s"), ("_mm", "mm"), ("_n", "N"), ("_uv", "µV"), ("_v", "V")):
        if column.endswith(suffix):
            return unit
    return ""


def to_dataframe(csv_text: str, sidecar: dict[str, Any] | None = None, *, run_id: int | None = None) -> pd.DataFrame:
    """Parses a trace CSV into a DataFrame of floats.

    An empty ``position`` (the calibration could not place the load) reads
    as NaN. Raises ``ValueError`` naming the problem when the text is not a
    trace (no header, or a header without ``t_s``).
    """
    if not csv_text.strip():
        raise ValueError("the trace is empty (no header)")
    df = pd.read_csv(io.StringIO(csv_text), dtype=float)
    if "t_s" not in df.columns:
        raise ValueError(f"not a trace: its header has no t_s column ({list(df.columns)})")
    attrs: dict[str, Any] = {}
    if sidecar:
        attrs.update(sidecar)
        attrs["sidecar"] = dict(sidecar)
    if run_id is not None:
        attrs.setdefault("run_id", run_id)
    attrs["units"] = {c: unit_of(c) for c in df.columns}
    attrs["descriptions"] = {c: DESCRIPTIONS.get(c, "") for c in df.columns}
    df.attrs.update(attrs)
    return df


def plot_trace(df: pd.DataFrame, ax: Axes | None = None, *, against: str = "x_mm", title: str | None = None) -> Axes:
    """Plots a trace's shear and normal force against carriage position
    (``against="t_s"``: against time) with matplotlib, and returns the axes.

    Needs the ``plot`` extra (matplotlib).
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(7, 3.5))
    x = df[against]
    ax.plot(x, df["fx_n"] * 1e3, label="shear $F_x$", lw=0.8)
    ax.plot(x, df["fz_n"] * 1e3, label="normal $F_z$", lw=0.8)
    ax.set_xlabel(f"{DESCRIPTIONS.get(against, against)} ({unit_of(against)})")
    ax.set_ylabel("force (mN)")
    run = df.attrs.get("run_id")
    ax.set_title(title if title is not None else (f"run {run}" if run is not None else "trace"))
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    return ax
