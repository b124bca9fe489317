"""Wait for the pipeline's main.evaluate_mpc job, then launch run seeds 1..19 (one reward
member each, alternating) with the same config, and the random agent on run seeds 10..19.

    .venv/bin/python extras.py <work dir>/pipeline-state.json <service data dir>

(Run with PYTHONPATH at the repository. In the fourth blocks run the random job it launched,
34, at priority -1, was cancelled and relaunched unchanged at priority 5 as job 35, so that it
ran before the MPC episodes.)"""

import json
import sys
import time
from pathlib import Path

from backend.pipeline.client import ServiceClient

URL = "http://127.0.0.1:8765"
state_path = Path(sys.argv[1])
token = (Path(sys.argv[2]) / "pipeline-admin-token").read_text().strip()
c = ServiceClient(URL, token)
while True:
    jobs = json.loads(state_path.read_text())["jobs"]
    if "main.evaluate_mpc" in jobs:
        break
    time.sleep(30)
job_id = jobs["main.evaluate_mpc"]  # pipeline-state.json maps step names to job ids
job = c.get(f"/api/v1/jobs/{job_id}")
cfg = dict(job["config"])
print("base", job_id, json.dumps(cfg), flush=True)
out = {"base": job_id, "mpc": [], "random": []}
for k in range(1, 20):
    j = c.launch("evaluate_agent", {**cfg, "run_seeds": [k], "reward_members": [k % 2]}, priority=0)
    out["mpc"].append(j["id"])
rcfg = dict(c.get(f"/api/v1/jobs/{jobs['random.evaluate']}")["config"])
j = c.launch("evaluate_agent", {**rcfg, "run_seeds": list(range(10, 20))}, priority=-1)
out["random"].append(j["id"])
print(json.dumps(out), flush=True)
(Path(sys.argv[2]) / "extras.json").write_text(json.dumps(out, indent=1))
