"""Write the example trials of the README: a hand-held multi-pass cut and a robotic cut.

Run from the repository root: ``python tests/data/make_example_data.py``. Deterministic (fixed
seed). Plain CSV ``t,x,y,z`` (time [s], tip in the robot base frame [mm], 20 Hz) along the line
(the paper task): (550, -50, 200) to (550, 50, 200), normal +z,
target depth 4 mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RATE_HZ = 20.0
ENTRY = np.array([550.0, -50.0, 200.0])


def _to_base(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Plan frame (x along +y_base, y = -x_base, z = +z_base) to base frame [mm]."""
    return np.c_[ENTRY[0] - y, ENTRY[1] + x, ENTRY[2] + z]


def manual(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Four overlapping hand-held passes, wandering laterally and over-penetrating to ~7 mm."""
    xs, ys, zs = [], [], []
    for k, target in enumerate((3.0, 5.0, 6.5, 7.5)):
        n = int(15.0 * RATE_HZ)
        x = np.linspace(-1.0, 99.0, n) if k % 2 == 0 else np.linspace(98.5, 1.5, n)
        depth = target + 0.8 * np.sin(x / 9.0 + k) + 0.2 * rng.standard_normal(n)
        ramp = np.clip(np.minimum(np.abs(x - x[0]), np.abs(x - x[-1])) / 3.0, 0.0, 1.0)
        xs.append(x)
        ys.append(1.0 * np.sin(x / 13.0 + k) + 0.3 * rng.standard_normal(n))
        zs.append(2.0 - (2.0 + depth) * ramp)
    return np.concatenate(xs), np.c_[np.concatenate(ys), np.concatenate(zs)]


def robotic(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Plunge at x = 0, one pass at 3 mm/s and 4 mm depth, retraction at x = 100."""
    plunge = np.linspace(10.0, -4.0, int(14.0 * RATE_HZ))
    feed = np.arange(0.0, 100.0, 3.0 / RATE_HZ)
    retract = np.linspace(-4.0, 10.0, int(2.8 * RATE_HZ))
    x = np.r_[np.zeros(plunge.size), feed, np.full(retract.size, 100.0)]
    z = np.r_[plunge, np.full(feed.size, -4.0), retract] + 0.03 * rng.standard_normal(x.size)
    y = 0.1 * rng.standard_normal(x.size)
    return x, np.c_[y, z]


def _write(path: Path, x: np.ndarray, yz: np.ndarray) -> None:
    tip = _to_base(x, yz[:, 0], yz[:, 1])
    t = np.arange(x.size) / RATE_HZ
    lines = ["t,x,y,z"] + [
        f"{a:.3f},{b:.4f},{c:.4f},{d:.4f}" for a, (b, c, d) in zip(t, tip, strict=True)
    ]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    here = Path(__file__).parent
    rng = np.random.default_rng(2025)
    _write(here / "M1_1.csv", *manual(rng))
    _write(here / "R1_1.csv", *robotic(rng))


if __name__ == "__main__":
    main()
