"""``torchsub fit``: dive logs -> a fitted parameter file, with its uncertainty and a held-out check.

The pieces: :mod:`torchsub.deploy.ardulog` reads the logs onto one clock,
:mod:`torchsub.envs.sysid` fits the batched model to them (method, loss, priors and
bounds in its docstring), :mod:`torchsub.envs.vehicles.parameter_file` writes the
result where ``envs.make(..., parameters=PATH)``, ``torchsub train
--parameters`` and ``torchsub serve sitl-bridge --parameters`` read it.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import torch

from torchsub.envs.sysid import ITERS

from . import DeployError
from .diveplan import plan_json

__all__ = ["FitOptions", "fit_logs", "plan_json", "plot_predictions"]


def _model(model: str, frame: str, prior: str | None, dt: float):
    from torchsub import envs

    opts = {"dt": dt}
    if model == "bluerov2_6dof":
        opts.update(frame=frame, action_mode="thrusters")
    if prior is not None:
        opts["parameters"] = prior
    return envs.make_model(model, **opts)


#: input leads tried (s): the log's outputs are moved this much earlier (:meth:`torchsub.deploy.ardulog.DiveLog.outputs`;
#: negative: later, as a thruster that spins up behind its command)
LEADS = (-0.05, 0.0, 0.05, 0.1, 0.2)


#: accelerometer leads tried (s; the logged IMU moved this much earlier: ArduSub filters it and logs it behind the
#: motion, :meth:`torchsub.deploy.ardulog.DiveLog.accel`)
ACCEL_LEADS = (0.0, 0.02, 0.04, 0.06)
#: the accelerometer is used only where its windows are finite on at least this share of every log's valid steps
MIN_ACCEL_SHARE = 0.5
#: L-BFGS iterations of each lead scan's short fit (it ranks leads and needs no convergence; the fit itself runs
#: :data:`torchsub.envs.sysid.ITERS`)
SCAN_ITERS = 50


def _scan(loss, xs, refine_rounds: int, report) -> tuple[float, dict]:
    """The ``x`` of least ``loss(x)``: over ``xs``, then ``refine_rounds`` times halfway to the best one's neighbours,
    then at the vertex of the parabola through the best three. Returns ``(best, {x: loss})``.

    The fit's loss is steep in a lead, and the parameters follow it (on SITL with 50 Hz outputs,
    docs/results/system-identification.md, "The set-up and the fit": the short fits' loss was 10754 at the best
    input lead, −0.003 s, 19219 at +0.0125 and 29233 at +0.025 s), hence the refining.
    """
    losses: dict[float, float] = {}

    def at(x):
        losses[x] = round(float(loss(x)), 2)
        report(x, losses[x])

    if len(xs) == 1:
        return xs[0], losses
    for x in xs:
        at(x)
    for _ in range(refine_rounds):
        ordered = sorted(losses)
        k = ordered.index(min(losses, key=losses.get))
        for j in (k - 1, k + 1):
            if 0 <= j < len(ordered):
                at(round((ordered[k] + ordered[j]) / 2, 5))
    ordered = sorted(losses)
    k = ordered.index(min(losses, key=losses.get))
    if refine_rounds and 0 < k < len(ordered) - 1:
        (x0, x1, x2), (f0, f1, f2) = ordered[k - 1:k + 2], [losses[x] for x in ordered[k - 1:k + 2]]
        den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
        if den != 0:
            vertex = x1 - 0.5 * ((x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)) / den
            if x0 < vertex < x2 and round(vertex, 5) not in losses:
                at(round(vertex, 5))
    return min(losses, key=losses.get), losses


@dataclass(frozen=True)
class FitOptions:
    """The options of a fit (``torchsub fit``'s flags); :func:`fit_logs` takes them as keywords."""

    model: Literal["bluerov2_6dof", "bluerov2_4dof"] = "bluerov2_6dof"
    """the model to fit: bluerov2_6dof (from motor outputs) or bluerov2_4dof (the report's model, from pilot
    axes)."""
    frame: Literal["vectored", "vectored_6dof"] = "vectored_6dof"
    """6-DOF thruster frame of the vehicle that flew the logs (and of --plan)."""
    prior: Optional[str] = None
    """start and prior values: a parameter set or file (default the model's own)."""
    out: Path = Path("fitted.json")
    """the parameter file to write (envs.make(..., parameters=PATH), torchsub train/sitl-bridge --parameters)."""
    validate: tuple[Path, ...] = ()
    """held-out logs: open-loop prediction errors of the fitted and of the prior model on them."""
    horizon: Optional[int] = None
    """steps per segment (default 20 = 2 s for the 6-DOF model, 1 for the 4-DOF model)."""
    stride: Optional[int] = None
    """steps between segment starts (default 3; 1 for the 4-DOF model)."""
    iters: int = 400
    """L-BFGS iterations of the fit (envs.sysid.ITERS; the lead scans' short fits run 50)."""
    blocks: int = 5
    """jackknife blocks for the uncertainty (0: Hessian only)."""
    dt: float = 0.1
    """the log's resampling step and the model's control period (s)."""
    predict_s: float = 5.0
    """the --validate prediction horizon (s)."""
    plot: Optional[Path] = None
    """also plot the held-out predictions against the log here (PNG; needs --validate)."""
    inputs: Literal["mean", "sample"] = "mean"
    """each model step's input: the logged outputs' mean over the step, or their sample at its start."""
    leads: Optional[tuple[float, ...]] = None
    """input leads to scan (s; the logged outputs moved this much earlier, negative later; default
    deploy.fit.LEADS); the fit uses the one with the least loss."""
    accel: bool = True
    """also fit the accelerometer's acceleration where every log has one (6-DOF; --no-accel: the states alone)."""



def fit_logs(logs, model: str = "bluerov2_6dof", frame: str = "vectored_6dof", prior: str | None = None,
             out: Path | None = Path("fitted.json"), validate=(), horizon: int | None = None, stride: int | None = None,
             iters: int = ITERS, blocks: int = 5, dt: float = 0.1, predict_s: float = 5.0, plot: Path | None = None,
             leads=LEADS, refine_rounds: int = 2, timing_variants: int = 3, inputs: str = "mean",
             accel: bool = True, accel_leads=ACCEL_LEADS, progress: bool = True) -> dict:
    """Read ``logs``, fit, write ``out`` (a parameter file with the fit's report), check on ``validate`` logs.

    A log is a ``.bin``, a ``.tlog``, or ``DIVE.bin+DIVE.tlog`` (the motor outputs from the telemetry's faster
    stream, :mod:`torchsub.deploy.ardulog`). ``inputs``: each model step's input is the logged outputs' ``mean`` over the
    step, or their ``sample`` at its start.

    The input lead (how much the logged outputs trail the motion they cause) is chosen from ``leads``, then
    ``refine_rounds`` times halfway to the best one's neighbours, then at the vertex of the parabola through the
    best three, by the loss of a short fit (:data:`SCAN_ITERS`) at each; the full fit runs at the best one.
    ``timing_variants`` refits with the logged output changes moved within their sampling interval give the
    input-timing uncertainty (:func:`torchsub.envs.sysid.fit`; 0: none). ``accel``: fit the accelerometer too, where every log
    has one (:mod:`torchsub.envs.sysid`), at the lead chosen the same way from ``accel_leads`` (with the input lead fixed).
    """
    leads = LEADS if leads is None else leads  # None: the default scan (torchsub fit without --leads)
    from torchsub.envs import sysid
    from torchsub.envs.vehicles.parameter_file import save_parameter_file

    from .ardulog import read_log, to_record

    def say(msg):
        if progress:
            print(f"fit: {msg}", file=sys.stderr, flush=True)

    if not logs:
        raise DeployError("no dive logs given")
    if not (0.5 <= predict_s <= 60.0):
        raise DeployError(f"predict_s must be in [0.5, 60] s, got {predict_s}")
    if inputs not in ("mean", "sample"):
        raise DeployError(f"inputs must be 'mean' or 'sample', got {inputs!r}")
    mean = inputs == "mean"
    m = _model(model, frame, prior, dt)
    dives = []
    for p in logs:
        log = read_log(p, dt=dt)
        say(f"{p}: {log.duration_s:.1f} s, {float(log.valid.double().mean()):.1%} valid ({log.kind}: "
            + ", ".join(f"{k} {v}" for k, v in log.counts.items()) + ")")
        dives.append(log)
    records = [to_record(log, m, mean=mean) for log in dives]
    try:
        exc = sysid.excitation(m, records)
    except ValueError as e:
        raise DeployError(f"{', '.join(map(str, logs))}: {e}") from None
    if exc["not_excited"]:
        say(f"not excited: {', '.join(exc['not_excited'])} (their parameters stay near the prior)")
    leads = tuple(float(x) for x in leads)
    if not leads or any(not (-0.5 <= x <= 1.0) for x in leads):
        raise DeployError(f"leads must be in [-0.5, 1] s, got {leads}")
    accel_leads = tuple(float(x) for x in accel_leads)
    if not accel_leads or any(not (-0.5 <= x <= 1.0) for x in accel_leads):
        raise DeployError(f"accel_leads must be in [-0.5, 1] s, got {accel_leads}")

    def short_fit(records):
        return sysid.fit(m, records, horizon=horizon, stride=stride, iters=min(SCAN_ITERS, iters), blocks=0)

    # the outputs' lead, on the states alone
    def input_loss(x):
        return short_fit([to_record(log, m, x, mean=mean) for log in dives]).loss

    lead, lead_losses = _scan(input_loss, leads, refine_rounds, lambda x, f: say(f"input lead {x:.3f} s: loss {f:.1f}"))
    # then the accelerometer's, with it, where the logs have one (6-DOF)
    with_acc = accel and model == "bluerov2_6dof" and all(log.accel_times is not None for log in dives)
    if with_acc:  # usable: the accelerometer's windows finite on most valid steps of every log
        shares = [float(torch.isfinite(log.accel(0.0)[log.valid]).all(-1).double().mean()) for log in dives]
        if min(shares) < MIN_ACCEL_SHARE:
            say(f"accelerometer on only {min(shares):.0%} of the valid steps of a log (needs {MIN_ACCEL_SHARE:.0%}; "
                f"a sparse stream?): fitting the states alone")
            with_acc = False
    acc_lead, acc_losses = None, {}
    if with_acc:
        def accel_loss(x):
            return short_fit([to_record(log, m, lead, mean=mean, accel_lead_s=x) for log in dives]).loss

        acc_lead, acc_losses = _scan(accel_loss, accel_leads, refine_rounds,
                                     lambda x, f: say(f"accelerometer lead {x:.3f} s: loss {f:.1f}"))
    elif accel and model == "bluerov2_6dof" and any(log.accel_times is None for log in dives):
        say("no accelerometer in " + ", ".join(log.path for log in dives if log.accel_times is None)
            + ": fitting the states alone")
    records = [to_record(log, m, lead, mean=mean, accel_lead_s=acc_lead) for log in dives]
    gen = torch.Generator().manual_seed(0)
    variants = [[to_record(log, m, lead, jitter=gen, mean=mean).inputs for log in dives] for _ in range(timing_variants)]
    say(f"fitting {model} ({frame if model == 'bluerov2_6dof' else 'report model'}), input lead {lead:.3f} s, "
        + (f"accelerometer lead {acc_lead:.3f} s ..." if with_acc else "without an accelerometer ..."))
    res = sysid.fit(m, records, horizon=horizon, stride=stride, iters=iters, blocks=blocks, progress=say,
                    input_variants=variants, accel=accel)
    say(f"{res.segments} segments of {res.horizon} steps, {res.iterations} evaluations, {res.seconds:.1f} s, "
        f"reduced chi2 {res.chi2_reduced:.3g}")
    prior_name = prior or m.parameters
    result = {"model": model, "frame": frame if model == "bluerov2_6dof" else None, "prior": prior_name,
              "logs": [str(p) for p in logs], "excitation": exc, "inputs": inputs, "input_lead_s": lead,
              "input_lead_losses": {str(k): v for k, v in lead_losses.items()}, "accel_lead_s": acc_lead,
              "accel_lead_losses": {str(k): v for k, v in acc_losses.items()}, **res.as_dict(),
              "not_pinned": [r["name"] for r in res.report if not r["pinned"]]}
    if validate:
        n = int(round(predict_s / dt))
        held = [to_record(read_log(p, dt=dt), m, lead, mean=mean) for p in validate]  # predictions: no accelerometer
        prior_vals = m.parameter_values()
        result["validation"] = {"logs": [str(p) for p in validate],
                                "fitted": sysid.prediction_errors(m, res.values, held, n, max(n // 5, 1)),
                                "prior": sysid.prediction_errors(m, prior_vals, held, n, max(n // 5, 1))}
        if plot is not None:
            result["plot"] = str(plot_predictions(m, {"fitted": res.values, f"prior ({prior_name})": prior_vals},
                                                  held[0], n, Path(plot)))
    if out is not None:
        names = ["+".join(Path(x).name for x in str(p).split("+")) for p in logs]  # DIVE.bin+DIVE.tlog: both
        src = (f"torchsub fit of {model} to {', '.join(names)} (prior {prior_name}); "
               f"fitted: {', '.join(sysid.FIT_KEYS[model])}")
        result["parameter_file"] = str(save_parameter_file(out, model, res.values, src, fit=result))
    return result


def plot_predictions(model, variants: dict, record, horizon: int, path: Path, windows: int = 4) -> Path:
    """Open-loop predictions of each parameter variant against the log, over ``windows`` evenly spaced windows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchsub.envs import sysid

    x0, u, y, _ = sysid.segments([record], horizon, horizon)
    x0 = sysid.prediction_start(model, x0, y)
    pick = torch.linspace(0, x0.shape[0] - 1, min(windows, x0.shape[0])).long()
    cols = ((0, "north (m)"), (1, "east (m)"), (2, "down (m)"))
    fig, axes = plt.subplots(len(pick), len(cols), figsize=(4.2 * len(cols), 2.6 * len(pick)), squeeze=False)
    t = model.dt * torch.arange(1, horizon + 1)
    preds = {}
    with torch.no_grad():
        for name, vals in variants.items():
            vt = {k: torch.as_tensor(v, dtype=torch.float64).reshape(-1) for k, v in vals.items()}
            preds[name] = sysid.predict(model, vt, x0[pick], u[pick])
    for r, _ in enumerate(pick):
        for c, (col, label) in enumerate(cols):
            ax = axes[r, c]
            ax.plot(t, y[pick[r], :, col], "k", lw=1.6, label="log (EKF)")
            for name, p in preds.items():
                ax.plot(t, p[r, :, col], lw=1.1, ls="--", label=name)
            ax.set_title(f"window {int(pick[r])}: {label}", fontsize=9)
            ax.grid(alpha=0.3)
            if r == 0 and c == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"{model.name}: open-loop predictions over {horizon * model.dt:.1f} s from the log's state")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
