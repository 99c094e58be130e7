"""Labelled Meta-World benchmark generator (see README.md and generate.py)."""
