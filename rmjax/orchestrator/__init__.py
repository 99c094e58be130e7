"""Closed-loop execution on the monitor's predictions (issue 11).

``graph``: task graphs of skills and the ``Orchestrator`` that advances and recovers on a
monitor's ``Prediction``; ``monitors``: the bundle in process or over HTTP, and the refusal of
a monitor that does not fit the simulator; ``scoring``: Table II from ground truth and alarms;
``filmstrip``: annotated frames. The Meta-World skills, faults and trials live in
``data_pipelines/metaworld/`` (``skills.py``, ``closed_loop.py``, ``table2.py``).
"""
