"""The service process's CPU by thread in the every-frame city run: one JSON line per run.

    .venv/bin/python bench/service_threads.py [SECONDS]

Runs ``bench/sim.py``'s ``breakdown_rtf`` with the traffic leaves on every camera frame (the real
service in its own process, the node in this one) and reads the service's /proc (Linux) where
breakdown_rtf reads its CPU (after the first tick and at the end): its CPU per simulated second
(user and system), its minor page faults, and each of its threads' CPU by name (``python``: the
runner, the tick; ``rx-0``/``rx-1``: Zenoh's receive threads, which run the sensor callbacks;
``tx-0``, ``net-0``). bench/sim_threads.py is the same for the simulator's process. Run it from
main's tree and a branch's alternately (PYTHONPATH and cwd there) and compare medians.
``SVC_ZENOH_RUNTIME`` set: the service's ``ZENOH_RUNTIME`` (Zenoh's thread pools) is that.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path.cwd() if (Path.cwd() / "racetree").is_dir() else Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TCK = os.sysconf("SC_CLK_TCK")


def _bench_sim():
    """bench/sim.py, loaded by path (the name ``sim`` is the simulator's package)."""
    spec = importlib.util.spec_from_file_location("bench_sim", ROOT / "bench" / "sim.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _snapshot(pid: int) -> dict:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tasks: dict[str, int] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            tf = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # a thread that ended meanwhile
            continue
        tasks[name] = tasks.get(name, 0) + int(tf[11]) + int(tf[12])
    return {"minflt": int(fields[7]), "utime": int(fields[11]), "stime": int(fields[12]), "tasks": tasks}


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    bench_sim = _bench_sim()
    snaps: list[dict] = []
    proc_cpu = bench_sim._proc_cpu_s

    def snapshot_too(pid: int) -> float:  # breakdown_rtf reads the service's CPU here
        snaps.append(_snapshot(pid))
        return proc_cpu(pid)

    bench_sim._proc_cpu_s = snapshot_too
    runtime = os.environ.get("SVC_ZENOH_RUNTIME")
    if runtime:
        popen = subprocess.Popen

        class ServicePopen(popen):
            def __init__(self, *a, **kw):
                kw["env"] = {**os.environ, "ZENOH_RUNTIME": runtime}
                super().__init__(*a, **kw)

        bench_sim.subprocess.Popen = ServicePopen
    with tempfile.TemporaryDirectory() as tmp:
        tree = bench_sim.traffic_trees(Path(tmp))["traffic, every frame"]
        out = bench_sim.breakdown_rtf(seconds, tree=tree)
    a, b = snaps[-2], snaps[-1]
    sim_s = out["sim_s"]
    out["svc_minflt_per_sim_s"] = (b["minflt"] - a["minflt"]) / sim_s
    out["svc_user_ms"] = 1000 * (b["utime"] - a["utime"]) / TCK / sim_s
    out["svc_sys_ms"] = 1000 * (b["stime"] - a["stime"]) / TCK / sim_s
    out["threads_ms"] = {k: round(1000 * (v - a["tasks"].get(k, 0)) / TCK / sim_s, 1)
                         for k, v in b["tasks"].items() if v - a["tasks"].get(k, 0)}
    out["load"] = os.getloadavg()[0]
    print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
    main()
