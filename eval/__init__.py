"""Evaluation harness for sapa-filter: datasets, experts, victims, the attack matrix, the report.

Run from the repository root as `python -m eval.<module>` (see eval/README.md). The harness
never reimplements the filter: every poisoned dataset comes from the `sapa-filter` binary.
"""
