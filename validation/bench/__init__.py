"""Benchmarks: ``tapjump bench io | sim | render | track | stress`` and the combined report.

Each module exposes ``add_arguments(parser)`` and ``run(args) -> int`` for the command line.
"""
