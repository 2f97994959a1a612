"""Seeded studies of the RMP paper's claims: ``rmp experiment NAME``.

``spec`` expands a study YAML (``configs/experiments/NAME.yaml``) into runs, ``runner`` trains and
evaluates the missing ones (one JSON per run under ``results/NAME/``) and ``report`` turns the
JSONs into ``docs/results/NAME.md`` and a figure.
"""
