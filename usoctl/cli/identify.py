"""``usoctl identify``: the joint compliance of the (simulated) cell, written to a bench cell file.

Runs the identification routine (:mod:`usoctl.calibration.compliance_routine`) on the
simulated rig (:class:`usoctl.sim.identification_rig.SimulatedRig`: the bench cell's elastic
plant of the given seed and its tracker), prints per joint the nominal, identified (+- std)
and true stiffness (true: simulation only) and the Cartesian compliance at the cut pose (the
blade at the line start at the target depth), and writes the bench cell file with
``[compensation] stiffness_nm_rad`` set to the identified stiffness, for the compensator
(:attr:`usoctl.sim.bench_cell.BenchCell.compensation_stiffness`).
"""

from __future__ import annotations

import datetime as _dt
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..testbed.identification import FALLBACK_PRIOR_SPREAD, identify_simulated, prior_spread
from .common import EXIT_OK, number_in, output_file
from .progress import Progress


def _seed(text: str) -> int:
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"{text!r}: allowed: 0 to {2**32 - 1}")
    return v


def register(subparsers) -> None:
    """Add the ``identify`` subcommand."""
    p = subparsers.add_parser(
        "identify",
        help="identify the cell's joint compliance (simulated cell) into a bench cell file",
        description="Move the simulated cell to poses near the cut (the blade above the line "
        "start and end at the approach height, out of the bone, and small joint offsets that "
        "keep it above the surface), load the blade tip with "
        "+-LOAD N along the base axes, measure the external joint torques and the tracked tip "
        "(the bench cell's tracker model), fit the joint compliance (MAP, prior at the "
        "nominal one) and write the bench cell file with [compensation] stiffness_nm_rad = "
        "the identified stiffness. Exit 0: written, 2: bad input.",
    )
    p.add_argument("--bench-cell", default="default", metavar="CELL", help="default|stress|FILE")
    p.add_argument(
        "--seed",
        type=_seed,
        default=0,
        help="seed of the simulated plant (its true stiffness; as the speed sweep's trial)",
    )
    p.add_argument("--out", required=True, metavar="FILE.toml", help="bench cell file to write")
    p.add_argument(
        "--constraints", metavar="SET.toml", help="constraint set of the cut (default: shipped)"
    )
    p.add_argument(
        "--load",
        type=number_in(0.5, 40.0, "N"),
        default=10.0,
        metavar="N",
        help="test load per axis [N] (default 10)",
    )
    p.add_argument(
        "--window",
        type=number_in(0.1, 10.0, "s"),
        default=1.0,
        metavar="S",
        help="averaging window per load [s] (default 1)",
    )
    p.add_argument(
        "--prior-spread",
        type=number_in(0.01, 10.0),
        metavar="FRACTION",
        help="prior std of each compliance as a fraction of the nominal one (default: the "
        f"cell's stiffness spread; {FALLBACK_PRIOR_SPREAD:g} when that is 0)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="only the two poses above the line start and end, no joint offsets (faster; "
        "fewer joints identified)",
    )
    p.set_defaults(func=cmd_identify)


def _matrix_rows(*mats: np.ndarray) -> list[str]:
    return ["   ".join(" ".join(f"{v * 1e3:8.4f}" for v in m[r]) for m in mats) for r in range(3)]


def cmd_identify(args) -> int:
    """Identify the simulated cell's joint stiffness, print the table and the Cartesian
    compliance, write the bench cell file with the identified stiffness."""
    from ..plan import load_plan
    from ..sim.bench_cell import resolve_bench_cell

    out = output_file("--out", args.out)
    bench = resolve_bench_cell(args.bench_cell)
    plan = load_plan(args.constraints)
    prior = prior_spread(bench, args.prior_spread)
    result = identify_simulated(
        bench,
        args.seed,
        plan,
        quick=args.quick,
        load=args.load,
        window=args.window,
        prior=prior,
        progress=_progress_printer(bench, args, prior),
    )
    fit = result.run.fit
    lines = _stiffness_table(bench, fit, result.rig.true_stiffness, prior)
    lines += _compliance_lines(bench, plan, result)
    comment = _identified_comment(bench, args, prior, result)
    _write_identified_cell(out, bench, fit.stiffness, comment)
    lines.append(f"wrote {out}: [compensation] stiffness_nm_rad = identified")
    sys.stdout.write("\n".join(lines) + "\n")
    return EXIT_OK


def _progress_printer(bench, args, prior: float) -> Callable[[int, int, float], None]:
    """The routine's progress callback: a header line at the first measurement, then a bar of
    the measurements done and the time simulated [s]."""
    started = False
    bar = Progress()

    def progress(done: int, total: int, simulated: float) -> None:
        nonlocal started
        if not started:
            started = True
            print(
                f"identify: {bench.name} cell, seed {args.seed}: {total // 6} poses x 6 loads of "
                f"{args.load:g} N, {args.window:g} s windows, prior spread {prior:g}",
                flush=True,
            )
        text = f"{done}/{total} measurements, {simulated:5.1f} s simulated"
        bar.update(done / total, text + ("\033[K" if bar.terminal else ""), 10 * done // total)
        if done == total:
            bar.close()

    return progress


def _stiffness_table(bench, fit, k_true: np.ndarray, prior: float) -> list[str]:
    """Per joint: the nominal, identified (+- std) and true stiffness [Nm/rad], and the
    posterior std of the compliance over the prior's."""
    ratio = fit.compliance_std / (prior / bench.joints.stiffness)
    return [
        "joint   nominal   identified +- std      true   [Nm/rad]   std/prior (compliance)",
        *(
            f"A{j + 1}   {bench.joints.stiffness[j]:9.0f}   {fit.stiffness[j]:9.0f} +- "
            f"{fit.stiffness_std[j]:6.0f}   {k_true[j]:7.0f}   {ratio[j]:10.2f}"
            + ("" if fit.well_identified[j] else "   (weakly excited: the prior decides)")
            for j in range(len(k_true))
        ),
    ]


def _compliance_lines(bench, plan, result) -> list[str]:
    """The Cartesian compliance J C J^T at the cut pose [mm/N], identified, true and nominal,
    the errors against the true one and the fit's figures."""
    from ..calibration.compliance import cartesian_compliance

    fit, rig = result.run.fit, result.rig
    k_true = rig.true_stiffness
    J = result.robot.state(result.cut_pose).jacobian[:3]
    C_id = fit.cartesian_compliance(J)
    C_true = cartesian_compliance(J, 1.0 / k_true)
    C_nom = cartesian_compliance(J, 1.0 / bench.joints.stiffness)

    def rel(C: np.ndarray) -> float:
        return float(np.linalg.norm(C - C_true) / np.linalg.norm(C_true))

    return [
        "Cartesian compliance J C J^T at the cut pose (line start, "
        f"{plan.target_depth * 1e3:g} mm deep) [mm/N]:",
        f"{'identified':>26}   {'true':>26}   {'nominal':>26}",
        *_matrix_rows(C_id, C_true, C_nom),
        f"error vs true (Frobenius): identified {rel(C_id) * 100:.2f} %, nominal "
        f"{rel(C_nom) * 100:.2f} %",
        f"fit: {fit.samples} load pairs, residual RMS {fit.residual_rms * 1e3:.4f} mm, "
        f"chi2/dof {fit.chi2_per_dof:.2f}, {rig.time:.1f} s simulated",
    ]


def _identified_comment(bench, args, prior: float, result) -> list[str]:
    """The comment over the written stiffness: how, when and how well it was identified."""
    from ..sim.bench_cell import IDENTIFIED_MARK

    fit = result.run.fit
    well = " ".join(f"A{j + 1}" for j in np.flatnonzero(fit.well_identified)) or "none"
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return [
        f"{IDENTIFIED_MARK[2:]} (pair-load routine, {len(result.run.poses)} poses x 6 loads",
        f"of {args.load:g} N, {args.window:g} s windows) on the simulated {bench.name} cell, "
        f"seed {args.seed},",
        f"{now}; residual RMS {fit.residual_rms * 1e3:.4f} mm, chi2/dof {fit.chi2_per_dof:.2f}.",
        f"std [Nm/rad]: {[round(float(s), 1) for s in fit.stiffness_std]}",
        f"well identified: {well} (the others stay near the nominal prior, spread {prior:g}).",
    ]


def _write_identified_cell(out: Path, bench, stiffness: np.ndarray, comment: list[str]) -> None:
    """Write ``bench`` with ``[compensation] stiffness_nm_rad`` = ``stiffness`` [Nm/rad] to
    ``out``, and check that the file reads back as the cell with this stiffness.

    Raises:
        UsageError: ``--out`` cannot be written, or its stiffness does not read back.
    """
    from ..sim.bench_cell import load_bench_cell, with_compensation_stiffness

    text = with_compensation_stiffness(bench, stiffness, comment, out.parent)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as e:
        raise UsageError(f"--out {str(out)!r}: cannot write the file: {e.strerror or e}") from e
    written = load_bench_cell(out)  # the file must read back as the cell with this stiffness
    k_written = written.compensation.stiffness
    if k_written is None or not np.allclose(k_written, stiffness, rtol=1e-4):
        raise UsageError(f"--out {str(out)!r}: the written stiffness does not read back")
