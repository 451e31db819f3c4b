"""The benchmarks behind ``aquashield bench``: each prints its figures (and ``--json``)."""
