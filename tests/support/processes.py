"""Processes as Linux's ``/proc`` shows them: for tests that kill servers, workers and arena
processes and check what is left."""

from __future__ import annotations

from pathlib import Path


def children(pid: int, name: bytes) -> list[int]:
    """The pids of ``pid``'s child processes whose command line contains ``name``."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (proc / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid and name in cmdline:
            pids.append(int(proc.name))
    return pids


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie has exited: it only waits for its parent to reap it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
