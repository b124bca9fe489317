"""Once each arm's pipeline has launched its main.evaluate_mpc job (run seed 0), launch its
run seeds 1..N (one reward member each, alternating) with the same config; seed k at
priority -k, so that every arm's seed k runs before any arm's seed k + 1 and the pipelines'
own jobs (priority 0) go first. Also the random agent on run seeds 10..19.

    .venv/bin/python extras.py <service data dir> N ARM=WORKDIR ...

(Run with PYTHONPATH at the repository.) Writes <service data dir>/extras.json.
"""

import json
import sys
import time
from pathlib import Path

from backend.pipeline.client import ServiceClient

URL = "http://127.0.0.1:8765"
service = Path(sys.argv[1])
n = int(sys.argv[2])
arms = dict(a.split("=", 1) for a in sys.argv[3:])
c = ServiceClient(URL, (service / "pipeline-admin-token").read_text().strip())
out: dict = {"base": {}, "mpc": {arm: [] for arm in arms}, "random": []}
first = json.loads((Path(next(iter(arms.values()))) / "pipeline-state.json").read_text())
rcfg = dict(c.get(f"/api/v1/jobs/{first['jobs']['random.evaluate']}")["config"])
out["random"].append(
    c.launch("evaluate_agent", {**rcfg, "run_seeds": list(range(10, 20))}, priority=5)["id"]
)
(service / "extras.json").write_text(json.dumps(out, indent=1))
waiting = dict(arms)
while waiting:
    for arm, work in list(waiting.items()):
        state = Path(work) / "pipeline-state.json"  # an arm forked later has none yet
        jobs = json.loads(state.read_text())["jobs"] if state.exists() else {}
        if "main.evaluate_mpc" not in jobs:
            continue
        base = jobs["main.evaluate_mpc"]
        cfg = dict(c.get(f"/api/v1/jobs/{base}")["config"])
        out["base"][arm] = base
        for k in range(1, n + 1):
            config = {**cfg, "run_seeds": [k], "reward_members": [k % 2]}
            out["mpc"][arm].append(c.launch("evaluate_agent", config, priority=-k)["id"])
        print(arm, "base", base, "extras", out["mpc"][arm], flush=True)
        del waiting[arm]
        (service / "extras.json").write_text(json.dumps(out, indent=1))
    time.sleep(30)
(service / "extras.json").write_text(json.dumps(out, indent=1))
