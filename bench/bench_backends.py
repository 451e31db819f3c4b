"""Prints the verification throughput of the local process pool and of Ray on the same
cores (same as `aquashield bench backends`; needs pip install 'aquashield[distributed]').

    python bench/bench_backends.py [--max-depth 12] [--rounds 3] [--workers 2]
"""

import sys

from aquashield.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "backends", *sys.argv[1:]]))
