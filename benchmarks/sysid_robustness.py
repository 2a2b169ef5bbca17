"""Does a waypoint policy need the right model? Exported policies flown on vehicles other than their own (prints JSON).

    python benchmarks/sysid_robustness.py POLICY.pt [POLICY.pt ...] [--truth benchmarks/sysid/heavy_truth.json]
        [--goals 200] [--seconds 8] [--hold-s 1]

Each policy flies, in the sim, :func:`obs_lag_hold.hold_test`'s seeded goals (from rest, ±0.6 m, ±1.5 rad) on each
vehicle below, and a goal counts as held when the vehicle stays 1 s within the policy's success thresholds
(``torchsub fly --target sitl``'s test; no observation lag). The vehicles: the policy's own model, the fit validation's
true vehicle (``--truth``), and von Benzon et al. 2022's Heavy (the default) with every added mass, every damping
coefficient (linear and quadratic) and the thrust scaled at the corners of the ±30 % box the fit's validation
draws its truth from (issue: "von Benzon with ±30 % on damping, added mass and thrust"), plus three beyond it:

* ``weak``: thrust ×0.7, added mass ×1.3, damping ×1.3;   ``agile``: thrust ×1.3, added mass ×0.7, damping ×0.7;
* ``sluggish``: thrust ×0.7, added mass ×1.3, damping ×0.7;   ``stiff``: thrust ×1.3, added mass ×0.7, damping ×1.3;
* ``half_thrust``: thrust ×0.5;   ``heavy_loaded``: thrust ×0.5, added mass ×2, damping ×0.5;
* ``quarter_thrust``: thrust ×0.25, added mass ×2, damping ×0.5.

Why: ``torchsub fit``'s sim-to-real check (docs/results/system-identification.md, "Sim-to-real") asks that a policy
trained on the fitted model fly the true vehicle better than one trained on the default; that needs a task whose
success depends on the model. This measures whether the waypoint task's does.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from obs_lag_hold import hold_test  # noqa: E402  (the one hold test)

TRUTH = Path(__file__).parent / "sysid" / "heavy_truth.json"
#: name -> (thrust, added mass, damping) multipliers on the default vehicle (module docstring)
CORNERS = {"weak": (0.7, 1.3, 1.3), "agile": (1.3, 0.7, 0.7), "sluggish": (0.7, 1.3, 0.7), "stiff": (1.3, 0.7, 1.3),
           "half_thrust": (0.5, 1.0, 1.0), "heavy_loaded": (0.5, 2.0, 0.5), "quarter_thrust": (0.25, 2.0, 0.5)}


def corner_files(directory: Path) -> dict[str, str]:
    """Write each :data:`CORNERS` vehicle as a parameter file in ``directory``; ``{name: path}``."""
    from torchsub import envs
    from torchsub.envs.vehicles.parameter_file import save_parameter_file

    base = envs.make_model("bluerov2_6dof", frame="vectored_6dof").parameter_values()
    plain = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in base.items()}
    out = {}
    for name, (thrust, am, damp) in CORNERS.items():
        v = dict(plain)
        v["thrust_scale"] = float(plain["thrust_scale"]) * thrust
        v["added_mass"] = [x * am for x in plain["added_mass"]]
        v["linear_damping"] = [x * damp for x in plain["linear_damping"]]
        v["quadratic_damping"] = [x * damp for x in plain["quadratic_damping"]]
        path = directory / f"{name}.json"
        save_parameter_file(path, "bluerov2_6dof", v, f"von Benzon 2022 with thrust x{thrust}, added mass x{am}, "
                                                      f"damping x{damp} (benchmarks/sysid_robustness.py)")
        out[name] = str(path)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+")
    ap.add_argument("--truth", type=Path, default=TRUTH)
    ap.add_argument("--goals", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--hold-s", type=float, default=1.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from torchsub import envs
    from torchsub.deploy.export import load_policy

    if not args.truth.is_file():
        raise SystemExit(f"{args.truth} does not exist")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        vehicles = {"own": None, "truth": str(args.truth), **corner_files(Path(tmp))}
        for p in args.policies:
            pol, man = load_policy(p)
            row = {"policy": p, "held": {}}
            for name, params in vehicles.items():
                opts = dict(man.get("model_options", {}))
                if params is not None:
                    opts["parameters"] = params
                model = envs.make_model(man["model"], **opts)
                row["held"][name] = hold_test(pol, man, model, [0], args.goals, args.hold_s, args.seconds)["0"]["held"]
            rows.append(row)
            print(f"{Path(p).name:<22} " + "  ".join(f"{k} {v:.1%}" for k, v in row["held"].items()), file=sys.stderr,
                  flush=True)
    print(json.dumps({"truth": str(args.truth), "corners": CORNERS, "goals": args.goals, "hold_s": args.hold_s,
                      "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
