"""The `cdpr` command and its sub-commands, benchmarks and the vcan harness."""

__version__ = "0.1.0"
