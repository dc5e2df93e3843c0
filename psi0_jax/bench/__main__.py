"""`make bench`: every benchmark in turn; each prints a table and writes bench/results/*.json.

    python -m psi0_jax.bench                                   # System-1, System-2, System-0, pipeline
    python -m psi0_jax.bench --only system0 --worlds 8,32 --steps 20

Flags after `--only NAME` go to that benchmark (see `python -m psi0_jax.bench.NAME --help`).
The benchmarks take different flags, so running all of them takes none.
"""

import argparse

from psi0_jax.bench import pipeline, system0, system1, system2
from psi0_jax.runs.cli import run_main

BENCHES = {"system1": system1.main, "system2": system2.main, "system0": system0.main,
           "pipeline": pipeline.main}


def main(argv: list[str] | None = None) -> None:
    # No -h of its own, so `--only NAME --help` reaches that benchmark's parser.
    parser = argparse.ArgumentParser(description=__doc__, add_help=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=sorted(BENCHES), help="run just this benchmark")
    args, rest = parser.parse_known_args(argv)
    if args.only is None and {"-h", "--help"} & set(rest):
        parser.print_help()
        return
    if rest and args.only is None:
        parser.error(f"flags {rest} need --only to say which benchmark they are for")
    for name, bench in BENCHES.items():
        if args.only in (None, name):
            bench(rest)


if __name__ == "__main__":
    run_main(main)
