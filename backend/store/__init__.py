"""Database operations of the service, one module per concept of the paper.

Keyword-only and typed, one transaction owned by the caller: these functions add and flush
rows but never commit. The caller commits (a route handler before it answers, a worker when
its job's outputs are promoted), so several of them compose into one atomic change. Each
change also writes an :class:`~backend.tables.AuditEntry` (:mod:`backend.store.audit`).

- :mod:`~backend.store.demonstrations`: recorded episodes (``models`` calls one a
  Trajectory) and the filters that select them;
- :mod:`~backend.store.datasets`: immutable train/test splits of demonstrations;
- :mod:`~backend.store.registry`: trained models and evaluation results;
- :mod:`~backend.store.clips`: query rounds and their clips (``models`` calls a clip a
  Query);
- :mod:`~backend.store.sketches`: the sketch queue's leases and sketch submission;
- :mod:`~backend.store.stats`: the paper's statistics of actions and sketches (numpy only).
"""
