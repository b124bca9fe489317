"""The episode table of the four-arm run: each arm's stored episodes, then the random-actions
baseline on the arenas the arms were deployed in (by arena seed) and on all its 20.

    .venv/bin/python table.py <service data dir> LABEL=JOBS ... random=JOBS

(JOBS: comma-separated evaluate_agent job ids; ``random`` last.) Rows as
``scripts/episode-table`` makes them.
"""

import sys
from importlib.machinery import SourceFileLoader
from pathlib import Path

table = SourceFileLoader(
    "episode_table", str(Path(__file__).resolve().parents[3] / "scripts" / "episode-table")
).load_module()
root = Path(sys.argv[1])
arms = [a.split("=", 1) for a in sys.argv[2:]]
*agents, (_, random_jobs) = arms
print(
    "| agent | episodes (arenas) | apples | unsafe steps | separate violations "
    "| episodes with one | turning | farthest |"
)
print("|---|---:|---:|---:|---:|---:|---:|---:|")
arenas: set[int] = set()
for label, jobs in agents:
    found = table.episodes(root, jobs.split(","))
    arenas |= {seed for seed, _ in found}
    if found:
        print(table.row(label, found))
random = table.episodes(root, random_jobs.split(","))
print(table.row("random actions, the same arenas", [e for e in random if e[0] in arenas]))
print(table.row("random actions, 20 arenas", random))
