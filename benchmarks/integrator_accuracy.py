"""6-DOF integrator accuracy: RK4 with 1 and 2 sub-steps vs a 20-sub-step reference.

    python benchmarks/integrator_accuracy.py

256 vehicles, 10 s (100 control steps) of bang-bang commands redrawn every
second, float64. Prints, per parameter set / frame / action mode, the max and
mean position error (m) and the max body-rate error (rad/s) as JSON.
"""

from __future__ import annotations

import json

import torch

from torchsub.envs.vehicles.bluerov2_6dof import BlueROV2_6DOF


def trajectory(substeps: int, parameters: str, frame: str, mode: str, batch: int = 256) -> torch.Tensor:
    m = BlueROV2_6DOF(frame=frame, parameters=parameters, action_mode=mode, substeps=substeps)
    p = m.default_params([batch], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = m.initial_state(torch.zeros(batch, 3, dtype=torch.float64), torch.zeros(batch, dtype=torch.float64))
    out = []
    for k in range(100):
        if k % 10 == 0:
            a = torch.sign(torch.rand(batch, m.action_dim, generator=g, dtype=torch.float64) - 0.5)
        x = m.step(x, a, p)
        out.append(x)
    return torch.stack(out)


def main() -> None:
    torch.set_num_threads(1)
    rows = []
    for parameters in ("von_benzon_2022", "wu_2018"):
        for frame, mode in (("vectored", "pilot"), ("vectored_6dof", "pilot"), ("vectored_6dof", "thrusters")):
            ref = trajectory(20, parameters, frame, mode)
            for sub in (1, 2):
                x = trajectory(sub, parameters, frame, mode)
                e = (x[..., :3] - ref[..., :3]).norm(dim=-1)
                rows.append({
                    "parameters": parameters, "frame": frame, "action_mode": mode, "substeps": sub,
                    "pos_err_max_m": round(float(e.max()), 4), "pos_err_mean_m": round(float(e.mean()), 5),
                    "rate_err_max": round(float((x[..., 10:] - ref[..., 10:]).abs().max()), 3),
                })
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
