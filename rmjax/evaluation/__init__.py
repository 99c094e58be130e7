"""Offline evaluation of the monitor (paper "Offline Evaluation", "Metrics", Table I).

``runner``: the causal pass over every window of a held-out split, one prediction per timestep.
``report``: report.json, predictions.csv and the Markdown Table I over runs and seeds.
``plots``:  one timeline PNG per episode (phases, p_fail / p_comp, a strip of camera frames).
``offline``: one evaluation end to end (``evaluate_split``), what ``launch.evaluate`` runs.
"""
