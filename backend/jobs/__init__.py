"""Jobs: a queue in SQL, workers that lease jobs, and one module per job kind.

- ``queue``: enqueue, claim (``FOR UPDATE SKIP LOCKED`` / atomic ``UPDATE ... RETURNING``),
  heartbeat, finish, cancel, retry; every worker write is fenced by the lease token.
- ``runner``: what a worker does with a claimed job: one subprocess, tailed, heartbeated.
- ``run``: the subprocess entry point (``python -m backend.jobs.run <job_id>``).
- ``kinds``: the registry; one module per kind with its pydantic config and presets.
"""
