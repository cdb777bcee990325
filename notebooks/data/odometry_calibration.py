"""The table behind the estimator notebook's odometry section: per draw, robot and time (5 …
50 s), the distance each filter says its robot walked, its true horizontal error and its P.

    python notebooks/data/odometry_calibration.py DIR TABLE.csv LABEL

reads DIR/run*/mujoco.csv (`safecoop campaign models/campaigns/calibration-pair.toml --out
DIR/runN --run N`) and appends its rows, labelled LABEL (the filter they ran), to TABLE.csv."""

import csv
import re
import sys
from pathlib import Path

import numpy as np

TIMES = range(5, 55, 5)  # [s]
FIELDS = ["filter", "run", "robot", "t", "travelled_m", "err_x_m", "err_y_m", "P_xx", "P_xy", "P_yy", "standing"]


def run_index(path: Path) -> int:
    """N of DIR/runN/mujoco.csv."""
    return int(re.findall(r"\d+", path.parent.name)[-1])


def rows(path: Path, label: str):
    d = np.genfromtxt(path, delimiter=",", names=True)
    t = d["t"]
    run = run_index(path)
    for robot in (1, 2):
        speed = np.hypot(d[f"est_v{robot}_x"], d[f"est_v{robot}_y"])
        travelled = np.cumsum(speed * np.diff(t, prepend=t[0]))  # what the filter's ds sums
        for T in TIMES:
            k = int(np.searchsorted(t, T))
            if k < len(t):
                yield [label, run, robot, T, f"{travelled[k]:.5g}",
                       *(f"{d[f'base{robot}_{a}'][k] - d[f'est_base{robot}_{a}'][k]:.4e}" for a in "xy"),
                       *(f"{d[f'est_P{robot}_{c}'][k]:.4e}" for c in ("xx", "xy", "yy")), int(d["standing"][k])]


def main(folder: str, table: str, label: str) -> None:
    new = not Path(table).exists()
    with open(table, "a", newline="") as f:
        out = csv.writer(f)
        if new:
            out.writerow(FIELDS)
        runs = sorted(Path(folder).glob("run*/mujoco.csv"), key=run_index)
        for path in runs:
            out.writerows(rows(path, label))
        print(f"{len(runs)} runs → {table}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
