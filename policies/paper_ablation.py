"""Which reading of the paper do its results depend on? ``torchsub paper --ablate NAME=v1,v2,...``.

The paper (docs/spec.md §A) leaves many choices open (§A2): the unit of σ, action clipping, the ``a`` of
eq. 12, how lost-pipe steps are learnt, the cap of k, the waypoint radius, the camera footprint, the search
behaviour and the RBF widths (:class:`~torchsub.policies.paper.Reading`). :func:`run_ablation` runs the whole
5-repeat experiment (:func:`~torchsub.policies.paper_experiment.run_readings`: all seven learners, the right-turn
continuation and the validation runs) under many readings **in one batch of vehicles** (each row of the
batch learns and flies under its own reading), and tabulates which of the paper's results hold under each
(:func:`~torchsub.policies.paper_experiment.assess`): Fig. 5, Fig. 6, Fig. 7 and Table 1's ordering.

Readings are one factor at a time from a base reading (default :data:`~torchsub.policies.paper.DEFAULT_READING`),
or with ``grid=True`` every combination of the values given. Writes ``DIR/ablation.json`` (every curve and
validation run), ``DIR/ablation.md`` (the table) and ``DIR/ablation.png`` (Table 1 per reading, whole track and first 20 decisions).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from pathlib import Path

from .paper import DEFAULT_READING, PaperConfig, Reading, parse_ablation
from .paper_experiment import _atomic_json, assess, run_readings

__all__ = ["readings_from", "run_ablation", "table_markdown"]


def readings_from(specs, base: Reading = DEFAULT_READING, grid: bool = False) -> list[Reading]:
    """The readings of ``--ablate`` specs (``NAME=v1,v2`` strings): the base first, then one factor at a time
    (or, with ``grid``, every combination), without duplicates."""
    parsed = [parse_ablation(s) for s in specs]
    if not parsed:
        raise ValueError("--ablate needs at least one NAME=v1,v2,... (e.g. --ablate camera=1.0,1.9)")
    names = [n for n, _ in parsed]
    if len(set(names)) != len(names):
        raise ValueError(f"--ablate names a reading twice: {names}")
    out = [base]
    if grid:
        for combo in itertools.product(*(vals for _, vals in parsed)):
            out.append(dataclasses.replace(base, **dict(zip(names, combo))))
    else:
        for name, vals in parsed:
            out.extend(dataclasses.replace(base, **{name: v}) for v in vals)
    unique = []
    for r in out:
        if r not in unique:
            unique.append(r)
    return unique


def _yes(x: bool) -> str:
    return "yes" if x else "no"


def _se(se) -> str:
    return "–" if se is None else f"{se:.1f}"  # None: one repeat, no spread


def table_markdown(rows: list[dict]) -> str:
    """The readings-against-results table (one row per reading) as Markdown.

    Table 1 cells: greedy supervised CACLA (actor alone, mean of the repeats) vs the heuristic supervisor,
    over the whole track, then over its first 20 decisions (one training episode's length).
    """
    lines = ["| reading | Fig. 5 | Fig. 6 (skew ahead early) | Fig. 7 (Δ skew ± se) | Table 1, paper-style track: whole; first 20 | "
             "Table 1, our 45° track: whole; first 20 | converged: SARSA, CACLA, skews, sup., sup. skew | "
             "training track, 60 decisions: repeats that lose the pipe after decision 20 |",
             "|" + "---|" * 8]

    def t1(t):
        return (f"{t['supervised_cacla']:.0f} vs {t['heuristic']:.0f} {_yes(t['holds'])}; "
                f"{t['supervised_cacla_20']:.1f} vs {t['heuristic_20']:.1f} {_yes(t['holds_20'])}")

    for r in rows:
        a = r["assessment"]
        c = a["converged"]
        early = a["early_mean_return"]
        ahead = all(early[v] > early["cacla"] for v in ("cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45"))
        skews = "/".join(str(c[v]) for v in ("cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45"))
        lines.append(f"| {r['label']} | {_yes(a['fig5'])} | {_yes(a['fig6'])} ({_yes(ahead)}) | "
                     f"{_yes(a['fig7'])} ({a['fig7_difference']:+.1f} ± {_se(a['fig7_se'])}) | "
                     f"{t1(a['table1']['paper_validation'])} | {t1(a['table1']['validation'])} | "
                     f"{c['sarsa']}, {c['cacla']}, {skews}, {c['sup_cacla']}, {c['sup_cacla_skew_22.5']} of {a['repeats']} | "
                     f"{a['horizon']['repeats_losing_after_20'] if 'horizon' in a else '–'} |")
    return "\n".join(lines) + "\n"


def plot_ablation(rows: list[dict], out: Path, track: str = "paper_validation") -> Path:
    """Table 1 per reading on ``track``, over the whole track and over its first 20 decisions: greedy supervised
    CACLA (actor alone, and blended through k) against the heuristic supervisor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [r["label"] for r in rows]
    t = [r["assessment"]["table1"][track] for r in rows]
    y = np.arange(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(rows) + 1.8), sharey=True)
    for ax, suffix, title in ((axes[0], "", "whole track (to its end or 200 decisions)"),
                              (axes[1], "_20", "first 20 decisions (one training episode)")):
        for k, (key, name) in enumerate((("supervised_cacla", "supervised CACLA (actor)"), ("blend_k", "supervised CACLA (blend k)"),
                                         ("heuristic", "heuristic supervisor"))):
            ax.barh(y + (k - 1) * 0.27, [v[key + suffix] for v in t], height=0.27, label=name)
        ax.set_xscale("symlog", linthresh=10.0)
        ax.axvline(-23.2349, color="k", lw=0.8, ls="--")
        ax.axvline(-27.8590, color="k", lw=0.8, ls=":")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(f"accumulated reward on {track!r} (symlog; higher is better)", fontsize=8)
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(y, labels, fontsize=8)
    axes[0].invert_yaxis()
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=8,
               title="dashed / dotted lines: the paper's -23.23 (supervised CACLA) / -27.86 (heuristic)", title_fontsize=8)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_ablation(out: Path, specs, base: Reading = DEFAULT_READING, grid: bool = False, repeats: int = 5, episodes: int = 500,
                 seed: int = 0, progress: bool = True, cfg: PaperConfig = PaperConfig()) -> dict:
    """Run the experiment under every reading of ``specs`` in one batch; write and return the table (module docstring)."""
    readings = readings_from(specs, base, grid)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run_readings(readings, repeats, episodes, seed, cfg, progress, left_only=False)
    rows = [{"label": e["label"], "reading": e["reading"], "assessment": assess(e)} for e in res["readings"]]
    _atomic_json(out / "ablation.json", {"repeats": repeats, "episodes": episodes, "seed": seed, "specs": list(specs),
                                         "grid": grid, "rows": rows, "results": res["readings"]})
    table = table_markdown(rows)
    (out / "ablation.md").write_text(table)
    figure = plot_ablation(rows, out / "ablation.png")
    return {"readings": len(readings), "repeats": repeats, "episodes": episodes, "seed": seed, "table": table,
            "rows": [{"label": r["label"], **{k: r["assessment"][k] for k in ("fig5", "fig6", "fig7")},
                      "table1": {t: v["holds"] for t, v in r["assessment"]["table1"].items()}} for r in rows],
            "time_s": {**res["time_s"], "total": round(time.perf_counter() - t0, 1)}, "figure": str(figure),
            "out": str(out)}
