"""``python -m psirl.analysis.benchmark``: run the benchmarks chosen on the command line and print their figures."""

from __future__ import annotations

import argparse
import json

import jax

import psirl.analysis.benchmark as package
from psirl.analysis.benchmark.birl import bench_birl, bench_birl_gradient
from psirl.analysis.benchmark.deciding import bench_bootstrap, bench_broil
from psirl.analysis.benchmark.first_stage import bench_first_stage
from psirl.analysis.benchmark.fits import bench_maxent, bench_numpy_maxent, bench_sirl
from psirl.analysis.benchmark.gpirl import bench_gpirl
from psirl.analysis.benchmark.ladder import bench_scale, measure_ladder_row
from psirl.analysis.benchmark.planning import bench_planning
from psirl.analysis.benchmark.startup import bench_cli
from psirl.analysis.benchmark.timing import peak_rss_mib

#: ``--only`` names -> the benchmarks, in the order they run by default.
BENCHES = {
    "planning": bench_planning,
    "first_stage": bench_first_stage,
    "maxent": bench_maxent,
    "sirl": bench_sirl,
    "birl": bench_birl,
    "birl-gradient": bench_birl_gradient,
    "gpirl": bench_gpirl,
    "cli": bench_cli,
    "bootstrap": bench_bootstrap,
    "broil": bench_broil,
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m psirl.analysis.benchmark", description=package.__doc__.splitlines()[0]
    )
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--only", default=",".join(BENCHES), help=f"comma-separated subset of {list(BENCHES)}")
    parser.add_argument("--scale", action="store_true", help="the scale ladder (N = 10, 32, 64, 128) instead")
    parser.add_argument("--sizes", default="10,32,64,128", help="grid sides of the scale ladder")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (default 7, --quick 3)")
    parser.add_argument(
        "--numpy-maxent",
        default=None,
        metavar="DIR",
        help="a local clone of MatthewJA/Inverse-Reinforcement-Learning: time its 20-epoch MaxEnt against a SIRL fit",
    )
    parser.add_argument("--scale-case", default=None, help=argparse.SUPPRESS)  # "N,length": one rung, JSON out
    args = parser.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 7)
    if args.scale_case is not None:
        n, length = (int(v) for v in args.scale_case.split(","))
        print(json.dumps(measure_ladder_row(n, length, repeats)))
        return
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s); repeats={repeats}")
    if args.scale:
        bench_scale(repeats, tuple(int(v) for v in args.sizes.split(",")))
        return
    for name in args.only.split(","):
        BENCHES[name.strip()](repeats if name != "sirl" else (1 if args.quick else 2))
    if args.numpy_maxent is not None:
        bench_numpy_maxent(repeats, args.numpy_maxent)
    print(f"\npeak resident memory: {peak_rss_mib():,.0f} MiB")


if __name__ == "__main__":
    main()
