"""Accuracy bench: usoctl hand-eye / pivot calibration against OpenCV on synthetic cells.

Two families of synthetic cells with known truth, body-frame Gaussian noise (per-axis std
``sigma`` mm and ``sigma`` deg) on both the flange and the marker measurements:

- ``random`` (:func:`usoctl.calibration.handeye.simulate_hand_eye`): flange positions in a
  300 mm box, orientations +-30 deg per axis, tracker ~2 m from the base, marker ~100 mm from
  the flange;
- ``planned`` (:class:`PlannedCells`): the flange poses ``usoctl calibrate plan-poses`` plans
  for the shipped setup (joint limits, the tracker's volume, facing, collisions).

For each family, noise level and pose count N, ``--trials`` seeded cells are solved by usoctl
(closed form + robust refinement) and,
on the same data, by OpenCV's ``calibrateRobotWorldHandEye`` (SHAH, LI) and
``calibrateHandEye`` (TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS; marker_in_flange only), in one
run; the ratios of the issue's targets are printed and saved per (sigma, N), next to the
propagated noise (:func:`usoctl.calibration.handeye.expected_error`, the Cramer-Rao bound).
Pivot: usoctl's weighted solve against the plain algebraic one-step solve.

Run::

    python bench/calibration_accuracy.py [--trials 100] [--cells random|planned|both]
        [--save out.json] [--png out.png]

Needs ``opencv-python-headless`` (a bench-only dependency, never a runtime one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from usoctl.calibration import handeye as he
from usoctl.calibration import pivot

NS = (10, 20, 50, 100)
NS_PLANNED = (10, 20, 50)
SIGMAS = (0.05, 0.1, 0.25)


def _cv_methods(cv2):
    rw = {
        "cv_SHAH": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
        "cv_LI": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
    }
    ax = {
        "cv_TSAI": cv2.CALIB_HAND_EYE_TSAI,
        "cv_PARK": cv2.CALIB_HAND_EYE_PARK,
        "cv_HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
        "cv_ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
        "cv_DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
    }
    return rw, ax


def _pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def solve_all(d, sigma, cv2):
    """Errors ``{method: (X_rot_deg, X_trans_mm, T_rot_deg, T_trans_mm)}`` on one cell."""
    A, M = d["flange_in_base"], d["marker_in_tracker"]
    X_true, T_true = d["marker_in_flange"], d["tracker_in_base"]
    out = {}
    noise = he.Noise(sigma, sigma, sigma, sigma)
    r = he.solve_hand_eye(A, M, noise=noise)
    out["usoctl"] = (
        *he.pose_error(r.marker_in_flange, X_true),
        *he.pose_error(r.tracker_in_base, T_true),
    )
    ee = he.expected_error(A, X_true, T_true, noise)
    out["usoctl_expected"] = (
        ee.marker_in_flange_rot_deg,
        ee.marker_in_flange_trans_mm,
        ee.tracker_in_base_rot_deg,
        ee.tracker_in_base_trans_mm,
    )
    out["usoctl_closed_form"] = (
        *he.pose_error(r.closed_form[0], X_true),
        *he.pose_error(r.closed_form[1], T_true),
    )
    if cv2 is None:
        return out
    rw, ax = _cv_methods(cv2)
    Mi = he.inverse_batch(M)  # tracker_in_marker = world2cam
    Ai = he.inverse_batch(A)  # base_in_flange = base2gripper
    Rw2c, tw2c = list(Mi[:, :3, :3]), list(Mi[:, :3, 3:])
    Rb2g, tb2g = list(Ai[:, :3, :3]), list(Ai[:, :3, 3:])
    for name, m in rw.items():
        Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(Rw2c, tw2c, Rb2g, tb2g, method=m)
        Y = _pose(Rbw, tbw)  # base_in_tracker
        Xinv = _pose(Rgc, tgc)  # flange_in_marker
        out[name] = (
            *he.pose_error(he.inverse(Xinv), X_true),
            *he.pose_error(he.inverse(Y), T_true),
        )
    Rg2b, tg2b = list(A[:, :3, :3]), list(A[:, :3, 3:])
    for name, m in ax.items():
        Rcg, tcg = cv2.calibrateHandEye(Rg2b, tg2b, Rw2c, tw2c, method=m)
        out[name] = (*he.pose_error(_pose(Rcg, tcg), X_true), np.nan, np.nan)
    return out


def stats(values):
    v = np.asarray(values, dtype=float)
    if np.all(np.isnan(v)):
        return None
    return {
        "median": float(np.nanmedian(v)),
        "p99": float(np.nanpercentile(v, 99)),
        "max": float(np.nanmax(v)),
    }


def ratios(methods: dict) -> dict | None:
    """The issue's targets on one (sigma, N) set of cells (medians over the same data).

    ``marker_in_flange``: usoctl over the best OpenCV method (any of the seven; target <= 0.8);
    ``tracker_in_base``: OpenCV SHAH over usoctl (target >= 5). ``None`` without OpenCV.
    """
    cv = {k: v for k, v in methods.items() if k.startswith("cv_")}
    if not cv:
        return None
    key_x, key_t = "marker_in_flange_trans_mm", "tracker_in_base_trans_mm"
    best = min(cv, key=lambda k: cv[k][key_x]["median"])
    ours = methods["usoctl"]
    return {
        "best_cv_marker_in_flange": best,
        "marker_in_flange_ratio": ours[key_x]["median"] / cv[best][key_x]["median"],
        "marker_in_flange_ok": ours[key_x]["median"] <= 0.8 * cv[best][key_x]["median"],
        "tracker_in_base_shah_ratio": cv["cv_SHAH"][key_t]["median"] / ours[key_t]["median"],
        "tracker_in_base_ok": cv["cv_SHAH"][key_t]["median"] >= 5.0 * ours[key_t]["median"],
    }


def random_cell(sigma: float, n: int, k: int) -> dict:
    """Cell ``k`` of the random family: :func:`he.simulate_hand_eye`'s 300 mm box, +-30 deg."""
    rng = np.random.default_rng([int(sigma * 1000), n, k])
    return he.simulate_hand_eye(n, rng, noise_trans_mm=sigma, noise_rot_deg=sigma)


class PlannedCells:
    """The planned family: the shipped calibration setup (tracker ~1.9 m away, marker ~130 mm
    from the flange), flange poses from ``usoctl calibrate plan-poses`` (four plans per N,
    seeds 0 to 3), true transforms the nominal ones off by up to a few mm and deg (seeded),
    the same body-frame noise as the random family."""

    def __init__(self) -> None:
        from usoctl.calibration import poses
        from usoctl.calibration.setup import load_setup
        from usoctl.model.kinematics import RobotModel

        self.setup = load_setup()
        self.model = RobotModel.load()
        self.poses = poses
        self.plans: dict[int, list[np.ndarray]] = {}

    def __call__(self, sigma: float, n: int, k: int) -> dict:
        if n not in self.plans:
            self.plans[n] = [
                self.poses.plan_poses(self.model, self.setup, n, seed=s).flange_in_base
                for s in range(4)
            ]
        rng = np.random.default_rng([int(sigma * 1000), n, k, 29])
        A = self.plans[n][k % 4]
        X = he.perturb_body(self.setup.marker_in_flange[None], 2.0, 1.0, rng)[0]
        T = he.perturb_body(self.setup.tracker_in_base[None], 10.0, 1.0, rng)[0]
        M = he.inverse(T) @ A @ X
        return {
            "flange_in_base": he.perturb_body(A, sigma, sigma, rng),
            "marker_in_tracker": he.perturb_body(M, sigma, sigma, rng),
            "marker_in_flange": X,
            "tracker_in_base": T,
        }


def hand_eye_rows(family: str, make_cell, ns, trials: int, cv2) -> list[dict]:
    """One row per (sigma, N): every method's error statistics and the target ratios."""
    rows = []
    for sigma in SIGMAS:
        for n in ns:
            errs: dict[str, list] = {}
            t0 = time.perf_counter()
            for k in range(trials):
                for name, e in solve_all(make_cell(sigma, n, k), sigma, cv2).items():
                    errs.setdefault(name, []).append(e)
            row = {
                "cells": family,
                "sigma": sigma,
                "n": n,
                "trials": trials,
                "seconds": time.perf_counter() - t0,
                "methods": {},
            }
            for name, e in errs.items():
                e = np.array(e)
                row["methods"][name] = {
                    "marker_in_flange_rot_deg": stats(e[:, 0]),
                    "marker_in_flange_trans_mm": stats(e[:, 1]),
                    "tracker_in_base_rot_deg": stats(e[:, 2]),
                    "tracker_in_base_trans_mm": stats(e[:, 3]),
                }
            row["ratios"] = ratios(row["methods"])
            rows.append(row)
            print(f"hand-eye {family} sigma={sigma} N={n}: {row['seconds']:.1f} s", file=sys.stderr)
    return rows


def run(trials: int, cv2, families: tuple[str, ...] = ("random", "planned")) -> dict:
    results: dict = {"hand_eye": [], "pivot": []}
    if "random" in families:
        results["hand_eye"] += hand_eye_rows("random", random_cell, NS, trials, cv2)
    if "planned" in families:
        results["hand_eye"] += hand_eye_rows("planned", PlannedCells(), NS_PLANNED, trials, cv2)
    for sigma in SIGMAS:
        for n in (20, 50, 100):
            ours, alg = [], []
            for k in range(trials):
                rng = np.random.default_rng([int(sigma * 1000), n, k, 7])
                d = pivot.simulate_pivot(n, rng, noise_trans_mm=sigma, noise_rot_deg=sigma)
                r = pivot.solve_pivot(
                    d["marker_in_tracker"], noise_trans_mm=sigma, noise_rot_deg=sigma
                )
                ours.append(np.linalg.norm(r.tip_in_marker_mm - d["tip_in_marker_mm"]))
                tip, _, _ = pivot.algebraic_pivot(d["marker_in_tracker"])
                alg.append(np.linalg.norm(tip - d["tip_in_marker_mm"]))
            results["pivot"].append(
                {
                    "sigma": sigma,
                    "n": n,
                    "trials": trials,
                    "usoctl_tip_mm": stats(ours),
                    "algebraic_tip_mm": stats(alg),
                }
            )
    return results


def markdown(results: dict) -> str:
    lines = [
        "## Hand-eye: median [p99] error over trials",
        "",
        "| cells | sigma | N | method | X rot deg | X trans mm | T rot deg | T trans mm |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def cell(s):
        return "-" if s is None else f"{s['median']:.3f} [{s['p99']:.3f}]"

    for row in results["hand_eye"]:
        for name, m in row["methods"].items():
            lines.append(
                f"| {row['cells']} | {row['sigma']} | {row['n']} | {name} | "
                f"{cell(m['marker_in_flange_rot_deg'])} | {cell(m['marker_in_flange_trans_mm'])} | "
                f"{cell(m['tracker_in_base_rot_deg'])} | {cell(m['tracker_in_base_trans_mm'])} |"
            )
    lines += [
        "",
        "X = marker_in_flange, T = tracker_in_base; cv AX=XB methods give X only; "
        "usoctl_expected is the propagated noise (Cramer-Rao bound, RMS) on the same poses.",
        "",
        "## Targets: X usoctl / best OpenCV (<= 0.8), T OpenCV SHAH / usoctl (>= 5), medians",
        "",
        "| cells | sigma | N | best OpenCV for X | X ratio | T ratio (SHAH) |",
        "|---|---|---|---|---|---|",
    ]
    for row in results["hand_eye"]:
        r = row.get("ratios")
        if r is None:
            continue
        miss_x = "" if r["marker_in_flange_ok"] else " (missed)"
        miss_t = "" if r["tracker_in_base_ok"] else " (missed)"
        lines.append(
            f"| {row['cells']} | {row['sigma']} | {row['n']} | {r['best_cv_marker_in_flange']} | "
            f"{r['marker_in_flange_ratio']:.2f}{miss_x} | "
            f"{r['tracker_in_base_shah_ratio']:.2f}{miss_t} |"
        )
    lines += [
        "",
        "## Pivot: tip error [mm], median [p99]",
        "",
        "| sigma | N | usoctl | algebraic one-step |",
        "|---|---|---|---|",
    ]
    for row in results["pivot"]:
        lines.append(
            f"| {row['sigma']} | {row['n']} | {cell(row['usoctl_tip_mm'])} | "
            f"{cell(row['algebraic_tip_mm'])} |"
        )
    return "\n".join(lines)


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rows = [r for r in results["hand_eye"] if r["sigma"] == 0.1 and r["cells"] == "random"]
    for name in rows[0]["methods"]:
        for ax, key in zip(
            axes, ("tracker_in_base_trans_mm", "marker_in_flange_trans_mm"), strict=True
        ):
            s = [r["methods"][name][key] for r in rows]
            if s[0] is None:
                continue
            ax.plot([r["n"] for r in rows], [x["median"] for x in s], marker="o", label=name)
            ax.set_title(f"{key} (median, sigma 0.1)")
            ax.set_xlabel("poses N")
            ax.set_xscale("log")
            ax.set_yscale("log")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--save", help="write the results as JSON")
    parser.add_argument("--png", help="write a plot (sigma 0.1)")
    parser.add_argument("--no-opencv", action="store_true", help="usoctl only")
    parser.add_argument(
        "--cells",
        choices=("random", "planned", "both"),
        default="both",
        help="cell families: random box poses, planned poses of the shipped setup, or both",
    )
    args = parser.parse_args(argv)
    cv2 = None
    if not args.no_opencv:
        try:
            import cv2  # type: ignore[no-redef]
        except ImportError:
            print("opencv-python-headless is not installed: usoctl only", file=sys.stderr)
    families = ("random", "planned") if args.cells == "both" else (args.cells,)
    results = run(args.trials, cv2, families)
    results["opencv"] = None if cv2 is None else cv2.__version__
    print(markdown(results))
    if args.save:
        with open(args.save, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=1)
    if args.png:
        plot(results, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
