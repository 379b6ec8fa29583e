# %% [markdown]
# # The recoat-velocity study (thesis chapter 5)
#
# One recoat at each of 1, 2.5, 5 and 10 × V0 (V0 = 10 mm/s) at a 50 µm
# layer; the mean shear force on the blade over the pass, plotted against
# the velocity. Cells are marked `# %%` for Jupyter (jupytext) or VS Code;
# run as a script:
#
#     python velocity_study.py --url http://127.0.0.1:8470 --token "$TOKEN" --out study.png
#
# (the URL and token may also come from RECOATER_URL and RECOATER_TOKEN).

# %%
from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from recoater_client import Progress, Recoater  # noqa: E402

V0_MM_S = 10.0
FACTORS = (1.0, 2.5, 5.0, 10.0)


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__ or "recoat-velocity study")
    p.add_argument("--url", default=os.environ.get("RECOATER_URL", "http://127.0.0.1:8470"))
    p.add_argument("--token", default=os.environ.get("RECOATER_TOKEN"))
    p.add_argument("--layer-um", type=float, default=50.0)
    p.add_argument("--travel-mm", type=float, default=None, help="pass length (default: the configured travel)")
    p.add_argument("--repeats", type=int, default=1, help="recoats per velocity")
    p.add_argument("--out", default="velocity-study.png", help="the plot (PNG); the table goes beside it as .csv")
    return p.parse_args(argv)


# %% [markdown]
# ## Run the recoats
#
# Each recoat is a run of the daemon's history; `wait()` reports where the
# blade is as it goes, and `trace()` gives the force trace as a DataFrame.


# %%
def run_study(r: Recoater, args: argparse.Namespace) -> pd.DataFrame:
    rows = []
    for factor in FACTORS:
        v = V0_MM_S * factor
        for k in range(args.repeats):
            def show(p: Progress, v: float = v) -> None:
                print(f"\r  {v:5.1f} mm/s  {p.state:<9} {p.phase or '':<9} {100 * p.fraction:5.1f} %", end="", flush=True)

            run = r.recoat(velocity_mm_s=v, layer_um=args.layer_um, travel_mm=args.travel_mm)
            rec = run.wait(progress=show)
            print()
            df = run.trace()
            rows.append(
                {
                    "run": rec["id"],
                    "factor": factor,
                    "velocity_mm_s": v,
                    "repeat": k,
                    "fx_mean_n": df["fx_n"].mean(),
                    "fx_std_n": df["fx_n"].std(),
                    "fz_mean_n": df["fz_n"].mean(),
                    "samples": len(df),
                }
            )
    return pd.DataFrame(rows)


# %% [markdown]
# ## Plot the mean shear force against velocity


# %%
def plot(results: pd.DataFrame, out: str) -> None:
    by_v = results.groupby("velocity_mm_s")["fx_mean_n"]
    mean, spread = by_v.mean(), by_v.std().fillna(0.0)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.errorbar(mean.index, mean.values * 1e3, yerr=spread.values * 1e3, marker="o", capsize=3)
    ax.set_xscale("log")
    ax.set_xticks(mean.index, [f"{v:g}" for v in mean.index])
    ax.set_xlabel("blade velocity (mm/s)")
    ax.set_ylabel("mean shear force (mN)")
    ax.set_title("Recoat-velocity study")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


# %%
def main(argv: list[str]) -> int:
    args = parse_args(argv)
    with Recoater(args.url, token=args.token) as r:
        if not r.status()["stepper"]["homed"]:
            r.home()
        results = run_study(r, args)
    print(results.to_string(index=False))
    plot(results, args.out)
    table = os.path.splitext(args.out)[0] + ".csv"
    results.to_csv(table, index=False)
    print(f"plot: {args.out}\ntable: {table}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
