"""Prints the simulation throughput figures (same as `aquashield bench sim`).

    python bench/bench_sim.py [--boats 64] [--seconds 3]
"""

import sys

from aquashield.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "sim", *sys.argv[1:]]))
