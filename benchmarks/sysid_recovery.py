"""How well a ``torchsub fit`` parameter file recovers a known vehicle (prints JSON and a table).

Usage: ``python benchmarks/sysid_recovery.py runs/sysid/fit01.json benchmarks/sysid/heavy_truth.json``

Per fitted parameter: the fitted value, the truth, the prior, the relative error (none where the truth is 0),
the fit's relative standard deviation and whether the fit called it pinned; then the largest error among the
pinned parameters (the validation's must: within 10 %).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit", type=Path)
    ap.add_argument("truth", type=Path)
    args = ap.parse_args()
    fit = json.loads(args.fit.read_text())
    truth = json.loads(args.truth.read_text())["values"]
    rows = []
    for r in fit["fit"]["report"]:
        key, _, idx = r["name"].partition("[")
        t = truth[key][int(idx[:-1])] if idx else truth[key]
        rows.append({"name": r["name"], "fitted": round(r["value"], 4), "truth": t, "prior": r["prior"],
                     "rel_error": round(r["value"] / t - 1, 4) if t else None, "rel_std": round(r["rel_std"], 4),
                     "pinned": r["pinned"]})
    pinned = [r for r in rows if r["pinned"] and r["rel_error"] is not None]
    worst = max(pinned, key=lambda r: abs(r["rel_error"])) if pinned else None
    for r in rows:
        err = f"{100 * r['rel_error']:+.1f} %" if r["rel_error"] is not None else "(truth 0)"
        print(f"{r['name']:22s} fitted {r['fitted']:10.4f}  truth {r['truth']:10.4f}  prior {r['prior']:10.4f}  "
              f"{err:>10s}  rel std {100 * r['rel_std']:5.1f} %  {'pinned' if r['pinned'] else 'not pinned'}")
    print(json.dumps({"parameters": rows, "pinned": len(pinned), "worst_pinned": worst,
                      "input_lead_s": fit["fit"].get("input_lead_s"), "validation": fit["fit"].get("validation")}))


if __name__ == "__main__":
    main()
