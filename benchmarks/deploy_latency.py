"""Exported-policy inference latency and the runner's control-loop jitter against the test vehicle.

    python benchmarks/deploy_latency.py --run runs/ppo-4dof [--rate 20] [--seconds 20]

1. Exports the run (TorchScript + ONNX) to a temporary directory and times
   single-observation calls on one CPU thread (median, p99, µs), for the
   TorchScript module and, if installed, onnxruntime.
2. Flies the policy with the MAVLink runner over UDP loopback against the
   test vehicle (``torchsub serve test-vehicle``, its own process; no disturbance) at
   ``--rate`` Hz through a square of waypoints 0.8 m apart for ``--seconds``,
   and reports the control period (median) and its jitter ``|period − 1/rate|``
   (median, p99, ms), the per-cycle compute time and the waypoints reached.

3. Times a fixed pure-Python workload after 10 ms sleeps (``host_noise``):
   the machine's own scheduling noise, for comparison with the jitter.

Prints one JSON object. The runner and the vehicle share this machine's two
cores.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchsub.deploy.export import export_run, load_policy, policy_latency
from torchsub.deploy.runner import Runner, RunnerConfig


def onnx_latency(path: Path, obs_dim: int, calls: int = 2000) -> dict | None:
    try:
        import numpy as np
        import onnxruntime as ort
    except ImportError:
        return None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    x = np.zeros((1, obs_dim), dtype=np.float32)
    for _ in range(50):
        sess.run(None, {"observation": x})
    times = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        sess.run(None, {"observation": x})
        times.append((time.perf_counter_ns() - t0) / 1e3)
    times.sort()
    return {"calls": calls, "median_us": round(times[calls // 2], 1), "p99_us": round(times[math.ceil(0.99 * calls) - 1], 1)}


def host_noise(samples: int = 1000) -> dict:
    """Timing noise of this machine alone: a fixed ~0.2 ms pure-Python workload after a 10 ms sleep.

    Its p99 shows how much of the loop's jitter is the host's scheduling
    (a virtual machine's CPU steal, say) rather than the runner.
    """
    times = []
    for _ in range(samples):
        time.sleep(0.01)
        t0 = time.perf_counter()
        s = 0
        for i in range(5000):
            s += i * i
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {"work_ms_median": round(times[samples // 2], 3), "work_ms_p99": round(times[math.ceil(0.99 * samples) - 1], 3),
            "work_ms_max": round(times[-1], 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=Path("runs/ppo-4dof"), help="a run directory of `torchsub train` (4-DOF)")
    ap.add_argument("--rate", type=float, default=20.0, help="control rate (Hz) of the loop measurement")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "policy.pt"
        manifest = export_run(args.run, out)
        module, man = load_policy(out)
        n = man["observation"]["size"]
        result = {
            "run": str(args.run), "model": man["model"],
            "torchscript_latency": policy_latency(module, n),
            "onnxruntime_latency": onnx_latency(out.with_suffix(".onnx"), n) if "onnx" in manifest["files"] else None,
        }
        square = [(0.8, 0.0, 0.2, 0.0), (0.8, 0.8, 0.2, 0.0), (0.0, 0.8, 0.2, 0.0), (0.0, 0.0, 0.2, 0.0)]
        # the vehicle in its own process (as a real one is on its own computer): no GIL sharing with the runner
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        vehicle = subprocess.Popen([sys.executable, "-m", "torchsub.cli", "serve", "test-vehicle", "--port", str(port), "--model", man["model"],
                                    *(["--disturbance", "False"] if man["model"] == "bluerov2_4dof" else []),
                                    "--duration", str(args.seconds + 60)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            cfg = RunnerConfig(target=f"udpout:127.0.0.1:{port}", rate_hz=args.rate, arm=True,
                               duration_s=args.seconds, exit_on_arrival=False, connect_timeout_s=60)
            summary = Runner(out, square * 10, cfg).run()
        finally:
            vehicle.terminate()
            vehicle.wait(10)
        result["host_noise"] = host_noise()
        result["loop"] = {"rate_hz": args.rate, "seconds": args.seconds, "cycles": summary["cycles"],
                          "period_ms": summary.get("period_ms"), "vehicle_period_ms": summary.get("vehicle_period_ms"),
                          "cycle_compute_ms": summary.get("cycle_compute_ms"),
                          "overruns": summary["counts"]["overruns"], "waypoints_reached": len(summary["goals_reached"])}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
