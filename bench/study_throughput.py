"""Study throughput: cases per second of ``usoctl study`` at 1 and 2 local Dask workers.

Also the cases' own wall and CPU time, and the machine's load average around each run: on a
shared machine the ratio of the rates is bounded by the cores the others leave free, while a
case's CPU time shows whether the workers themselves slow each other down.

The same cases (the first ``--cases`` of the study file, default the shipped default study)
run on a fresh :class:`distributed.LocalCluster` of 1 worker process, then of 2, in one run of
this script: each cluster first warms every worker (the study's warm-up plugin), then the
clock runs from the submission of the cases to the last result. Prints the cases per second of
each, their ratio, and the median / p99 / max of the cases' own wall time [s]; ``--save``
writes them as JSON. The rows of both runs must be equal but for their timing columns (the
cases are a function of (seed, index) alone): the script says so, or stops.

    python bench/study_throughput.py                    # 16 cases of the default study
    python bench/study_throughput.py --cases 40 --save bench/results/study_throughput.json
    python bench/study_throughput.py --study my_study.toml --workers 1 2 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from usoctl.study.engine import WarmUp, case_task, make_client
from usoctl.study.spec import load_study, with_runs
from usoctl.study.store import deterministic


def measure(study, workers: int) -> dict:
    """Run every case of ``study`` on a new local cluster of ``workers`` processes."""
    load_before = os.getloadavg()[0]
    client = make_client(workers)
    try:
        warm = time.perf_counter()
        client.register_plugin(WarmUp(study), name=WarmUp.name)
        warm_s = time.perf_counter() - warm
        started = time.perf_counter()
        futures = client.map(case_task, [study] * study.runs, range(study.runs), pure=False)
        rows = client.gather(futures)
        wall = time.perf_counter() - started
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()
    case_s = np.array([r["wall_s"] for r in rows])
    cpu_s = np.array([r["cpu_s"] for r in rows])
    return {
        "workers": workers,
        "cases": study.runs,
        "wall_s": wall,
        "warm_up_s": warm_s,
        "cases_per_s": study.runs / wall,
        "case_wall_s": {
            "median": float(np.median(case_s)),
            "p99": float(np.percentile(case_s, 99)),
            "max": float(case_s.max()),
        },
        "case_cpu_s": {
            "median": float(np.median(cpu_s)),
            "p99": float(np.percentile(cpu_s, 99)),
            "max": float(cpu_s.max()),
            "total": float(cpu_s.sum()),
        },
        # The 1-minute load average of the machine before and after (other users' work too).
        "load_average": [load_before, os.getloadavg()[0]],
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--study", default=None, help="study file (default: the shipped one)")
    parser.add_argument("--cases", type=int, default=16, help="cases per run (default 16)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--save", metavar="JSON", help="write the figures to this file")
    args = parser.parse_args(argv)
    study = with_runs(load_study(args.study), args.cases)
    results = [measure(study, n) for n in args.workers]
    reference = deterministic(sorted(results[0]["rows"], key=lambda r: r["index"]))
    for r in results[1:]:
        if deterministic(sorted(r["rows"], key=lambda x: x["index"])) != reference:
            print(f"rows at {r['workers']} workers differ from {args.workers[0]}: a bug")
            return 1
    base = results[0]["cases_per_s"]
    print(f"study throughput: {study.runs} cases of {study.source} ({os.cpu_count()} cores)")
    print(
        f"{'workers':>7} {'cases/s':>8} {'ratio':>6} {'wall s':>7} {'warm-up s':>9} "
        f"{'case wall median/p99/max s':>27} {'case CPU median/p99/max s':>26} "
        f"{'load before/after':>18}"
    )
    for r in results:
        c, u, load = r["case_wall_s"], r["case_cpu_s"], r["load_average"]
        print(
            f"{r['workers']:>7} {r['cases_per_s']:>8.3f} {r['cases_per_s'] / base:>6.2f} "
            f"{r['wall_s']:>7.1f} {r['warm_up_s']:>9.1f} "
            f"{c['median']:>13.2f}/{c['p99']:.2f}/{c['max']:.2f} "
            f"{u['median']:>13.2f}/{u['p99']:.2f}/{u['max']:.2f} "
            f"{load[0]:>12.1f}/{load[1]:.1f}"
        )
    print("rows equal at every worker count (timing columns aside)")
    if args.save:
        out = {
            "study": study.source,
            "cases": study.runs,
            "machine": {
                "cores": os.cpu_count(),
                "python": sys.version.split()[0],
                "platform": platform.platform(),
                "load_average": list(os.getloadavg()),
            },
            "results": [{k: v for k, v in r.items() if k != "rows"} for r in results],
            "ratio": {str(r["workers"]): r["cases_per_s"] / base for r in results},
        }
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
