"""The whole ReQueST loop end to end through the service, with simulated people.

``request3d pipeline run`` drives a running service (or an embedded one it starts) exactly as
its users would: simulated contractors record demonstrations over the teleop WebSocket,
an operator's REST calls create datasets and launch jobs, simulated sketchers take clips from
the sketch queue, and the evaluations end in a report of apples eaten and safety violations
beside the paper's baselines.

- ``config``: sizes per preset (``tiny``, ``small``, ``paper``);
- ``client``: the REST client (one JSON error shape, jobs waited on);
- ``people``: simulated contractors (teleop, lockstep) and sketchers (sketch queue);
- ``service``: an embedded service in a temporary data folder, and accounts;
- ``run``: the procedure, resumable step by step;
- ``report``: the results table and figures.
"""
