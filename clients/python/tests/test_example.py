"""The velocity-study example runs against the daemon as a user would run
it: a subprocess with the URL and token, writing its plot and table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
from conftest import Daemon

from recoater_client import Recoater

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "velocity_study.py"


def test_the_velocity_study_example_writes_its_plot_and_table(daemon: Daemon, client: Recoater, tmp_path: Path) -> None:
    out = tmp_path / "study.png"
    p = subprocess.run(
        [sys.executable, str(EXAMPLE), "--url", daemon.url, "--out", str(out), "--travel-mm", "150"],
        env={"RECOATER_TOKEN": daemon.operator_token, "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    assert out.stat().st_size > 5000
    table = pd.read_csv(out.with_suffix(".csv"))
    assert list(table["velocity_mm_s"]) == [10.0, 25.0, 50.0, 100.0]
    # Each row is a completed run of the daemon with the stated velocity,
    # its mean shear the trace's.
    for row in table.itertuples():
        rec = client.run(int(row.run))
        assert rec["state"] == "completed"
        assert rec["params"]["velocity_mm_s"] == row.velocity_mm_s
        assert abs(rec["summary"]["fx_mean_n"] - row.fx_mean_n) < 1e-6 + 1e-3 * abs(row.fx_mean_n)
    # The blade met powder: at V0 the heap holds it back.
    assert table["fx_mean_n"].iloc[0] > 0.001
