"""The BlueROV2 model card: every parameter set on both frames at full stick, beside the vehicle's published figures.

    python benchmarks/model_card.py --out runs/model_card      # model_card.json + model_card.png, JSON printed

and benchmarks/results/model_card.json, which the docs' model card reads.

For each parameter set (ours, ``torchsub``, and the published ones: von Benzon 2022, Wu 2018, Einarsson &
Lipenitis 2020; docs/spec.md §D1) on the standard (``vectored``) and Heavy (``vectored_6dof``) frames, from rest,
level, in still water, float64, one full stick held for ``--seconds`` (default 40 s):

* the steady speed on each axis (forward, lateral, up, down: body u, v, −w, w in m/s; yaw: r in rad/s), the
  mean of the last 2 s, and the time to reach 63 % of it (s);
* the roll and pitch reached (largest |angle| and the final one, degrees) at full forward and at full lateral,
  in MANUAL (sticks straight to ArduSub's mixer) and in STABILIZE (ArduSub's attitude controllers, modelled).

Then the published figures of the real vehicle (with their sources) against the model, and the gap of each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch

from torchsub.envs.vehicles.bluerov2_6dof import DEFAULT_PARAMETERS, PARAMETER_SETS, PUBLISHED_SETS, BlueROV2_6DOF
from torchsub.envs.vehicles.thrusters import THRUST_CURVES

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from results import write_result  # noqa: E402

SETS = (DEFAULT_PARAMETERS, *PUBLISHED_SETS)
FRAMES = ("vectored", "vectored_6dof")
#: (name, stick axis, sign, state index of the response, its sign)
AXES = (("forward", "forward", 1.0, 7, 1.0), ("lateral", "lateral", 1.0, 8, 1.0), ("up", "throttle", 1.0, 9, -1.0),
        ("down", "throttle", -1.0, 9, 1.0), ("yaw", "yaw", 1.0, 12, 1.0))
KGF = 9.80665  # N per kgf

#: Published figures of the real vehicle, each with its source. ``model`` names the model figure it is held to.
PUBLISHED = (
    {"key": "thrust_16v_forward", "figure": "T200 thrust at full forward command, 16 V (N)", "value": 5.25 * KGF, "model": "thrust_full_N",
     "source": "Blue Robotics T200 test data: 5.25 kgf forward at 16 V (docs/spec.md §D1)"},
    {"key": "thrust_16v_reverse", "figure": "T200 thrust at full reverse command, 16 V (N)", "value": 4.07 * KGF, "model": "thrust_full_N",
     "source": "Blue Robotics T200 test data: 4.07 kgf reverse at 16 V (docs/spec.md §D1)"},
    {"key": "thrust_12v_forward", "figure": "T200 thrust at full forward command, 12 V (N)", "value": 3.71 * KGF, "model": "thrust_full_N",
     "source": "Blue Robotics T200 test data: 3.71 kgf forward at 12 V (docs/spec.md §D1)"},
    {"key": "mass_standard", "figure": "standard BlueROV2 mass in air, default ballast and battery (kg)", "value": 11.5, "model": "mass_vectored",
     "source": "Blue Robotics staff, discuss.bluerobotics.com/t/bluerov-heavy-2-technical-details/12667: 11-12 kg"},
    {"key": "pitch_full_forward_standard", "figure": "standard BlueROV2 pitch at full forward, stock trim (deg, upper bound)", "value": 15.0,
     "model": "pitch_full_forward_manual_vectored",
     "source": "discuss.bluerobotics.com/t/rov2-dives-downward-with-payload-skid-4-enclosure/9877: ~15° at forward "
               "is reported as a fault of an unbalanced payload; the stock vehicle 'moves as expected'"},
)


def run(parameters: str, frame: str, mode: str, axes, seconds: float) -> dict:
    """One full stick per batch element (``axes``: rows of :data:`AXES`), held from rest; per-step response and attitude."""
    model = BlueROV2_6DOF(frame=frame, parameters=parameters, mode=mode)
    B = len(axes)
    p = model.default_params([B], dtype=torch.float64)
    x = model.initial_state(torch.zeros(B, 3, dtype=torch.float64), torch.zeros(B, dtype=torch.float64))
    a = torch.zeros(B, model.action_dim, dtype=torch.float64)
    for i, (_, stick, sign, _, _) in enumerate(axes):
        a[i, model.action_names.index(stick)] = sign
    idx = torch.tensor([ax[3] for ax in axes])
    resp_sign = torch.tensor([ax[4] for ax in axes], dtype=torch.float64)
    resp, rp = [], []
    for _ in range(int(round(seconds / model.dt))):
        x = model.step(x, a, p)
        resp.append(x[torch.arange(B), idx] * resp_sign)
        rp.append(torch.stack(model.roll_pitch(x[:, :13]), -1))
    return {"t": model.dt * (torch.arange(len(resp), dtype=torch.float64) + 1), "response": torch.stack(resp, 1),
            "roll_pitch_deg": torch.rad2deg(torch.stack(rp, 1))}


def steady_and_t63(t: torch.Tensor, y: torch.Tensor, window_s: float = 2.0) -> tuple[float, float | None]:
    """The mean of the last ``window_s`` and the first time ``y`` reaches 63 % of it (None if never)."""
    n = max(1, int(round(window_s / float(t[1] - t[0]))))
    steady = float(y[-n:].mean())
    hit = (y.abs() >= 0.63 * abs(steady)).nonzero()
    return steady, (float(t[hit[0, 0]]) if len(hit) and steady != 0 else None)


def card(seconds: float) -> tuple[list[dict], dict]:
    rows, traces = [], {}
    for frame in FRAMES:
        for name in SETS:
            row = {"parameters": name, "frame": frame, "source": PARAMETER_SETS[name].source}
            out = run(name, frame, "manual", AXES, seconds)
            traces[(name, frame)] = out
            for i, (axis, *_rest) in enumerate(AXES):
                steady, t63 = steady_and_t63(out["t"], out["response"][i])
                row[f"{axis}_steady"] = round(steady, 4)
                row[f"{axis}_t63_s"] = None if t63 is None else round(t63, 2)
            for mode in ("manual", "stabilize"):
                att = out if mode == "manual" else run(name, frame, mode, AXES[:2], seconds)
                for i, axis in enumerate(("forward", "lateral")):
                    rp = att["roll_pitch_deg"][i]
                    for j, angle in enumerate(("roll", "pitch")):
                        row[f"{angle}_full_{axis}_{mode}_max_deg"] = round(float(rp[:, j].abs().max()), 2)
                        row[f"{angle}_full_{axis}_{mode}_final_deg"] = round(float(rp[-1, j]), 2)
            rows.append(row)
    return rows, traces


def gaps(rows: list[dict]) -> list[dict]:
    """Each published figure against the default set's model figure, with the relative gap."""
    ours = {r["frame"]: r for r in rows if r["parameters"] == DEFAULT_PARAMETERS}
    thrust_full = float(THRUST_CURVES["von_benzon_2022"](torch.tensor(1.0, dtype=torch.float64)))
    model_figures = {
        "thrust_full_N": thrust_full,
        "mass_vectored": BlueROV2_6DOF(frame="vectored").parameter_values()["mass"],
        "pitch_full_forward_manual_vectored": ours["vectored"]["pitch_full_forward_manual_max_deg"],
    }
    out = []
    for fig in PUBLISHED:
        m = model_figures[fig["model"]]
        gap = (m - fig["value"]) / fig["value"]
        out.append({**fig, "value": round(fig["value"], 3), "model_value": round(m, 3), "gap": round(gap, 3),
                    "within_25pct": abs(gap) <= 0.25 if "upper bound" not in fig["figure"] else m <= fig["value"]})
    return out


def plot(rows: list[dict], traces: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(15, 8))
    for k, frame in enumerate(FRAMES):
        for name in SETS:
            tr = traces[(name, frame)]
            ax[k, 0].plot(tr["t"], tr["response"][0], label=name)
            ax[k, 1].plot(tr["t"], tr["roll_pitch_deg"][0, :, 1], label=name)
        ax[k, 0].set(title=f"{frame}: surge u at full forward (MANUAL)", xlabel="t (s)", ylabel="u (m/s)")
        ax[k, 1].set(title=f"{frame}: pitch at full forward (MANUAL)", xlabel="t (s)", ylabel="pitch (deg)")
        sub = [r for r in rows if r["frame"] == frame]
        labels = ["forward", "lateral", "up", "down"]
        w = 0.8 / len(sub)
        for j, r in enumerate(sub):
            ax[k, 2].bar([i + j * w for i in range(len(labels))], [abs(r[f"{a}_steady"]) for a in labels], w,
                         label=r["parameters"])
        ax[k, 2].set_xticks([i + 0.4 - w / 2 for i in range(len(labels))], labels)
        ax[k, 2].set(title=f"{frame}: steady speed at full stick", ylabel="m/s")
    ax[0, 0].legend(fontsize=8)
    ax[0, 2].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0, help="how long each full stick is held (s)")
    ap.add_argument("--out", type=Path, default=None, help="folder for model_card.json and model_card.png")
    args = ap.parse_args()
    if not (math.isfinite(args.seconds) and 4.0 <= args.seconds <= 600.0):
        ap.error(f"--seconds must be in [4, 600], got {args.seconds}")
    torch.set_num_threads(1)
    rows, traces = card(args.seconds)
    result = {"seconds": args.seconds, "rows": rows, "published": gaps(rows)}
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "model_card.json").write_text(json.dumps(result, indent=1))
        result["plot"] = str(plot(rows, traces, args.out / "model_card.png"))
    print(json.dumps(result, indent=1))
    # the docs' tables read these (docs/results/model-card.md): rows by frame and set, published figures by key
    write_result("model_card", {"seconds": args.seconds,
                                "sets": {f: {r["parameters"]: r for r in rows if r["frame"] == f} for f in FRAMES},
                                "published": {g["key"]: g for g in result["published"]}})


if __name__ == "__main__":
    main()
