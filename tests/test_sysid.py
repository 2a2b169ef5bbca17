"""System identification (`torchsub fit`): parameter files, dive plans, log reading, the fit, bad input."""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import pytest
import torch

from torchsub import envs
from torchsub.deploy import DeployError
from torchsub.deploy.ardulog import LogError, held_outputs, read_log, to_record, window_mean
from torchsub.deploy.diveplan import AMPLITUDES, dive_plan, plan_duration, plan_json, read_plan
from torchsub.envs import sysid
from torchsub.envs.gnc import quat_rotate_inverse
from torchsub.envs.vehicles.parameter_file import ParameterFileError, load_parameter_file, save_parameter_file

DATA = Path(__file__).parent / "data"
TRUTH = Path(__file__).parents[1] / "benchmarks" / "sysid" / "heavy_truth.json"


# ----------------------------------------------------------------------------- parameter files
def test_parameter_file_reaches_the_env_and_the_bridge(tmp_path):
    vals = envs.make_model("bluerov2_6dof").parameter_values()
    vals["quadratic_damping"] = [2 * v for v in vals["quadratic_damping"]]
    vals["thrust_scale"] = 0.8
    path = save_parameter_file(tmp_path / "p.json", "bluerov2_6dof", vals, "test")
    env = envs.make("waypoint", model="bluerov2_6dof", frame="vectored_6dof", parameters=str(path), batch_size=[3])
    assert torch.allclose(env.params["quadratic_damping"][0], torch.tensor(vals["quadratic_damping"]))
    assert torch.allclose(env.params["thrust_scale"], torch.full((3,), 0.8))
    from torchsub.deploy.sitl_bridge import SitlBridge

    bridge = SitlBridge(port=0, frame="vectored_6dof", parameters=str(path))
    try:
        assert float(bridge.params["thrust_scale"][0]) == pytest.approx(0.8)
    finally:
        bridge.sock.close()
    # the 4-DOF model takes one too
    v4 = envs.make_model("bluerov2_4dof").parameter_values()
    v4["gain"] = [1.0, 1.0, 1.0, 2.0]
    p4 = save_parameter_file(tmp_path / "p4.json", "bluerov2_4dof", v4, "test")
    env4 = envs.make("waypoint", model="bluerov2_4dof", parameters=str(p4), batch_size=[2])
    assert env4.params["gain"][1].tolist() == [1.0, 1.0, 1.0, 2.0]


@pytest.mark.parametrize("edit, match", [
    (None, "does not exist"),
    ("{not json", "not readable JSON"),
    ({"format": "other"}, "not a torchsub parameter file"),
    ({"model": "bluerov2_4dof"}, "not 'bluerov2_6dof'"),
    ({"drop": "added_mass"}, "needs \\['added_mass'\\]"),
    ({"set": ("mass", float("nan"))}, "non-finite"),
    ({"set": ("mass", -1.0)}, "must be > 0"),
    ({"set": ("inertia", [1.0, 2.0])}, "list of 3"),
    ({"set": ("bogus", 1.0)}, "unknown parameter"),
])
def test_parameter_file_bad_input(tmp_path, edit, match):
    path = tmp_path / "bad.json"
    doc = {"format": "torchsub-parameters/1", "model": "bluerov2_6dof", "source": "t",
           "values": envs.make_model("bluerov2_6dof").parameter_values()}
    if isinstance(edit, str):
        path.write_text(edit)
    elif isinstance(edit, dict):
        if "drop" in edit:
            del doc["values"][edit["drop"]]
        elif "set" in edit:
            doc["values"][edit["set"][0]] = edit["set"][1]
        else:
            doc.update(edit)
        path.write_text(json.dumps(doc))
    with pytest.raises(ParameterFileError, match=match):
        load_parameter_file(path, "bluerov2_6dof")
    if edit is not None:  # through the model: a ValueError at construction, naming the model
        with pytest.raises(ValueError, match="bluerov2_6dof"):
            envs.make_model("bluerov2_6dof", parameters=str(path))
    with pytest.raises(ValueError, match="unknown parameters 'nope'"):
        envs.make_model("bluerov2_6dof", parameters="nope")


def test_train_config_records_a_parameter_file_absolute(monkeypatch, tmp_path):
    from torchsub.policies.configs import EnvConfig, TrainConfig

    monkeypatch.chdir(TRUTH.parent)
    cfg = TrainConfig(env=EnvConfig(model="bluerov2_6dof", parameters=TRUTH.name)).validate()
    assert Path(cfg.env.parameters).is_absolute() and Path(cfg.env.parameters) == TRUTH.resolve()
    with pytest.raises(ValueError, match="does not exist"):
        TrainConfig(env=EnvConfig(model="bluerov2_6dof", parameters=str(tmp_path / "x.json"))).validate()


# ----------------------------------------------------------------------------- the dive plan
def test_dive_plan_is_seeded_bounded_and_round_trips(tmp_path):
    a, b, c = dive_plan("vectored_6dof", 0), dive_plan("vectored_6dof", 0), dive_plan("vectored_6dof", 1)
    assert a == b and a != c and len(a) == len(c)
    assert 150 < plan_duration(a) < 240
    for _, axes in a:
        assert set(axes) == {"forward", "lateral", "throttle", "yaw", "roll", "pitch"}
        for k, v in axes.items():
            assert abs(v) <= AMPLITUDES[k][-1] + 1e-9
    # every axis is stepped both ways at its largest amplitude
    for k in ("forward", "lateral", "throttle", "yaw"):
        vals = [axes[k] for _, axes in a]
        assert max(vals) == pytest.approx(AMPLITUDES[k][-1]) and min(vals) == pytest.approx(-AMPLITUDES[k][-1])
    assert set(dive_plan("vectored", 0)[0][1]) == {"forward", "lateral", "throttle", "yaw"}
    doc = plan_json("vectored_6dof", 0)
    assert doc["rows"][0]["manual_control"]["z"] == 500  # neutral throttle
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(doc))
    assert read_plan(path) == [(t, {k: float(v) for k, v in ax.items()}) for t, ax in a]
    doc["rows"][3]["axes"]["forward"] = 2.0
    path.write_text(json.dumps(doc))
    with pytest.raises(DeployError, match="row 3 has bad axes"):
        read_plan(path)
    path.write_text("[]")
    with pytest.raises(DeployError, match="not a plan"):
        read_plan(path)
    with pytest.raises(DeployError, match="unknown frame"):
        dive_plan("x")


# ----------------------------------------------------------------------------- logs
def test_read_dataflash_log_of_ardusub_sitl():
    """The head (25 s) of a real ArduSub 4.7 SITL dive log (`torchsub fly excitation --target sitl`), read onto a 10 Hz grid."""
    log = read_log(DATA / "sitl_dive_head.bin")
    assert log.kind == "bin" and 24.0 < log.duration_s < 26.0
    assert {"RCOU", "XKF1", "XKQ", "IMU"} <= set(log.counts)
    # valid from the first motor output off neutral on (before it the bridge holds the vehicle at its start)
    first = int(log.valid.nonzero()[0])
    assert bool(log.valid[first:].all()) and 2.0 < float(log.t[first]) < 5.0  # spool-up, 2 s neutral
    assert float((log.pwm[:first, :8] == 1500).double().mean()) == 1.0
    assert torch.allclose(log.quat.norm(dim=-1), torch.ones(len(log.t), dtype=torch.float64))
    out = log.outputs(8)
    assert out.abs().max() <= 1.0 and float((out.abs() > 0.07).any(-1).double().mean()) > 0.3
    # the plan's first step is a forward step: motors 1-4 on, 5-8 (vertical) off, and the vehicle moves north
    on = (out[:, :4].abs() > 0.2).all(-1)
    assert bool(on.any()) and float(out[on][:, 4:].abs().max()) == 0.0
    assert float(log.vel_ned[on][:, 0].max()) > 0.2
    lead = log.outputs(8, lead_s=0.1)
    k = int(on.nonzero()[0])
    assert bool((lead[k - 1, :4].abs() > 0.2).all())  # the same change, one 0.1 s step earlier
    jittered = log.outputs(8, lead_s=0.05, jitter=torch.Generator().manual_seed(1))
    moved = (jittered != log.outputs(8, lead_s=0.05)).any(-1)
    assert 0 < int(moved.sum()) < len(moved) // 2  # only around the changes
    # the accelerometer: specific force, so -g on z while the bridge holds the vehicle level, and the CG's
    # acceleration (gravity put back at the logged attitude) zero there and along the EKF's velocity when moving
    f = log.accel()
    assert f is not None and bool(torch.isfinite(f[1:-1]).all())
    assert torch.allclose(f[2:first - 2], torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64), atol=0.05)
    model = envs.make_model("bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters")
    rec = to_record(log, model, accel_lead_s=0.0)
    acc = sysid.measured_acceleration(rec)
    assert float(acc[2:first - 2].abs().max()) < 0.05
    dv = (rec.state[2:, 7] - rec.state[:-2, 7]) / (2 * log.dt)  # surge: the EKF's body velocity, differenced
    a = 0.5 * (acc[1:-1, 0] + acc[:-2, 0])  # the same instants, from the accelerometer
    ok = log.valid[1:-1] & log.valid[2:] & torch.isfinite(a)
    assert float(torch.corrcoef(torch.stack((dv[ok], a[ok])))[0, 1]) > 0.9


def _tlog_of_rcou(path, bin_path, hz: float = 50.0, shift_s: float = 0.0, offset_s: float = 0.0):
    """A .tlog whose SERVO_OUTPUT_RAW is the .bin's RCOU held and streamed at ``hz`` on the same boot clock (plus
    ``offset_s``), with its values taken ``shift_s`` later (``shift_s`` != 0: another flight's outputs)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from torchsub.deploy import ardulog

    rows, _ = ardulog._read_messages(bin_path, "bin")
    t_rc, pwm = ardulog._table(rows["RCOU"], [f"C{i}" for i in range(1, 15)], bin_path, "RCOU")
    ts = torch.arange(float(t_rc[0]), float(t_rc[-1]), 1.0 / hz, dtype=torch.float64)
    vals = held_outputs(t_rc, pwm, ts + shift_s)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with open(path, "wb") as f:
        for k in range(len(ts)):
            us = int(round((float(ts[k]) + offset_s) * 1e6)) + 3  # sent just after the output was computed
            msg = mav.servo_output_raw_encode(us % 2**32, 0, *[int(v) for v in vals[k, :14]], 0, 0)
            f.write(struct.pack(">Q", int(1.7e15) + us) + msg.pack(mav))


def test_merged_bin_and_tlog_take_the_outputs_from_the_telemetry(tmp_path):
    """`DIVE.bin+DIVE.tlog`: states from the DataFlash log, the motor outputs at the telemetry's 50 Hz."""
    head = DATA / "sitl_dive_head.bin"
    tl = tmp_path / "dive.tlog"
    _tlog_of_rcou(tl, head)
    alone, merged = read_log(head), read_log(f"{head}+{tl}")
    assert merged.kind == "bin+tlog" and merged.counts["outputs_match_RCOU"] == 1.0
    assert merged.counts["outputs_interval_s"] == pytest.approx(0.02, abs=1e-3)
    assert float((merged.pwm_times[1:] - merged.pwm_times[:-1]).median()) < 0.03  # RCOU's is ~0.1 s
    n = min(len(merged.t), len(alone.t))  # the same grid where both cover it (its start moves by the 3 µs)
    assert n > len(alone.t) - 3 and torch.allclose(merged.quat[:n], alone.quat[:n], atol=1e-4)
    assert torch.equal(merged.valid[:n], alone.valid[:n])
    same = (merged.outputs(8)[:n] == alone.outputs(8)[:n]).all(-1)  # the same outputs, only finer in time
    assert float(same.double().mean()) > 0.99
    assert merged.path.endswith("dive.tlog") and to_record(merged, envs.make_model(
        "bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters")).inputs.shape == (len(merged.t), 8)
    # another flight's telemetry (its outputs 3 s off), a clock that does not overlap, missing or wrong files
    other = tmp_path / "other.tlog"
    _tlog_of_rcou(other, head, shift_s=3.0)
    with pytest.raises(LogError, match=r"matches .* only .* not the same flight"):
        read_log(f"{head}+{other}")
    later = tmp_path / "later.tlog"
    _tlog_of_rcou(later, head, offset_s=1000.0)
    with pytest.raises(LogError, match="does not overlap"):
        read_log(f"{head}+{later}")
    with pytest.raises(LogError, match="does not exist"):
        read_log(f"{head}+{tmp_path / 'none.tlog'}")
    with pytest.raises(LogError, match="from a telemetry .tlog"):
        read_log(f"{head}+{head}")
    with pytest.raises(LogError, match="DIVE.bin[+]DIVE.tlog"):
        read_log(f"{tl}+{tl}")


def test_held_outputs_mean_is_the_hold_s_average():
    ts = torch.tensor([0.0, 0.05, 0.12], dtype=torch.float64)
    v = torch.tensor([[0.0], [1.0], [-1.0]], dtype=torch.float64)
    t = torch.tensor([-0.1, 0.0, 0.04, 0.1], dtype=torch.float64)
    assert held_outputs(ts, v, t).flatten().tolist() == [0.0, 0.0, 0.0, 1.0]
    assert held_outputs(ts, v, t, lead_s=0.01).flatten().tolist() == [0.0, 0.0, 1.0, 1.0]
    mean = held_outputs(ts, v, t, mean_over=0.1).flatten()
    # [0, .1): half 0, half 1; [.04, .14): .01 of 0, .07 of 1, .02 of -1; [.1, .2): .02 of 1, .08 of -1
    assert torch.allclose(mean, torch.tensor([0.0, 0.5, 0.5, -0.6], dtype=torch.float64))


def test_window_mean_integrates_the_samples_interpolant():
    ts = torch.tensor([0.0, 0.04, 0.08, 0.12, 0.16], dtype=torch.float64)
    v = torch.stack((2.0 * ts + 1.0, ts.square()), -1)  # a line (exact) and a parabola (trapezoid rule)
    t = torch.tensor([0.0, 0.02, 0.06], dtype=torch.float64)
    m = window_mean(ts, v, t, 0.1)
    assert torch.allclose(m[:, 0], 2.0 * (t + 0.05) + 1.0)
    # the parabola's interpolant over [0, .1): the chords' areas; from the exact integral within the chord error
    exact = ((t + 0.1) ** 3 - t**3) / 3 / 0.1
    assert torch.allclose(m[:, 1], exact, atol=0.04**2 / 4)  # the interpolant is within h²/4 of it
    assert float(window_mean(ts, v, torch.tensor([-0.2], dtype=torch.float64), 0.1)[0, 0]) == 1.0  # before: held


def test_read_log_bad_input(tmp_path):
    with pytest.raises(LogError, match="does not exist"):
        read_log(tmp_path / "none.bin")
    (tmp_path / "x.csv").write_text("t,a\n")
    with pytest.raises(LogError, match="unknown kind"):
        read_log(tmp_path / "x.csv")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 40)
    with pytest.raises(LogError, match="junk.bin"):
        read_log(junk)
    short = tmp_path / "short.bin"  # truncated: the formats and parameters, then only a few seconds of flight
    short.write_bytes((DATA / "sitl_dive_head.bin").read_bytes()[:250_000])
    with pytest.raises(LogError, match=r"truncated|lacks|only"):
        read_log(short)
    # a telemetry log without the motor outputs names what is missing
    tl = tmp_path / "nomotors.tlog"
    _write_tlog(tl, *_sim_4dof(40), skip=("SERVO_OUTPUT_RAW",))
    with pytest.raises(LogError, match=r"motor outputs \(SERVO_OUTPUT_RAW\)"):
        read_log(tl)
    # recorded 80 min after boot, and across the uint32 µs wrap at 71.6 min: outputs on the boot clock all the same
    late = tmp_path / "late.tlog"
    _write_tlog(late, *_sim_4dof(40), boot_s=4280.0)
    log = read_log(late)
    assert log.duration_s > 35 and float(log.valid.double().mean()) > 0.9


def _sim_4dof(seconds: float, seed: int = 0, parameters: str = "report", idle: bool = False):
    """The 4-DOF model flown by the dive plan's sticks (standard frame axes), with its disturbance: (t, states, axes)."""
    model = envs.make_model("bluerov2_4dof", parameters=parameters)
    params = model.default_params([1], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    plan = dive_plan("vectored", seed, random_s=seconds)
    plan = plan[-int(seconds * 10):]  # the random section (all axes at once) and the end
    x = model.initial_state(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states, axes = [], []
    for _, a in plan:
        u = torch.tensor([[0.0 if idle else a[k] for k in ("forward", "lateral", "throttle", "yaw")]], dtype=torch.float64)
        states.append(x[0])
        axes.append(u[0])
        x = model.step(x, u, params, torch.randn(1, 4, generator=g, dtype=torch.float64))
    return torch.arange(len(plan), dtype=torch.float64) * 0.1, torch.stack(states), torch.stack(axes)


def _write_tlog(path, t, states, axes, skip=(), boot_s: float = 5.0):
    """A ground station's .tlog of that flight: SERVO_OUTPUT_RAW (the standard frame's mix), ATTITUDE,
    LOCAL_POSITION_NED at 10 Hz from the vehicle (sysid 1), each after its 8-byte time stamp."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from torchsub.envs.vehicles.thrusters import FRAMES, mix

    frame = FRAMES["vectored"]
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    model = envs.make_model("bluerov2_4dof")
    nav = model.navigation(states)
    out = mix(axes, frame, frame.axis_matrix().to(torch.float64))
    with open(path, "wb") as f:
        for k in range(len(t)):
            ms = int(round(1000 * float(t[k]))) + int(round(1000 * boot_s))
            pwm = [int(round(1500 + 400 * float(o))) for o in out[k]] + [1500, 1500]
            msgs = {
                "SERVO_OUTPUT_RAW": mav.servo_output_raw_encode((ms * 1000) % 2**32, 0, *pwm),  # uint32 µs
                "ATTITUDE": mav.attitude_encode(ms, 0.0, 0.0, float(nav["euler"][k, 2]), 0.0, 0.0,
                                                float(nav["body_rates"][k, 2])),
                "LOCAL_POSITION_NED": mav.local_position_ned_encode(ms, *[float(v) for v in nav["position_ned"][k]],
                                                                    *[float(v) for v in nav["velocity_ned"][k]]),
            }
            for name, msg in msgs.items():
                if name not in skip:
                    f.write(struct.pack(">Q", int(1.7e15 + ms * 1000)) + msg.pack(mav))


# ----------------------------------------------------------------------------- the fit
def test_fit_recovers_the_6dof_vehicle_from_its_motion():
    """Noise-free motion of the 'true' vehicle under 70 s of the plan: the fit from von Benzon's set lands on it."""
    truth = envs.make_model("bluerov2_6dof", frame="vectored_6dof", parameters=str(TRUTH))
    params = truth.default_params([1], dtype=torch.float64)
    x = truth.initial_state(torch.tensor([[0.0, 0.0, 10.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states, inputs = [], []
    for _, a in dive_plan("vectored_6dof", 0)[:700]:
        u = truth.thruster_outputs(torch.tensor([[a[k] for k in truth.action_names]], dtype=torch.float64))
        states.append(x[0])
        inputs.append(u[0])
        x = truth.step(x, torch.tensor([[a[k] for k in truth.action_names]], dtype=torch.float64), params)
    rec = sysid.Record(torch.stack(states), torch.stack(inputs), torch.ones(len(states), dtype=torch.bool), 0.1)
    # the prior whose unfitted values (mass, volume, inertia, CoB, C_A whole) are the truth's: von Benzon's set
    model = envs.make_model("bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters", parameters="von_benzon_2022")
    # 150 iterations: on the corrected geometry 60 left the heave added mass 10.8 % off (1.8 % at 150)
    res = sysid.fit(model, [rec], horizon=10, stride=5, iters=150, blocks=0)
    tv = load_parameter_file(TRUTH, "bluerov2_6dof")
    assert res.values["thrust_scale"] == pytest.approx(tv["thrust_scale"], rel=0.03)
    for key, j in (("quadratic_damping", 0), ("quadratic_damping", 1), ("added_mass", 2), ("linear_damping", 2)):
        assert res.values[key][j] == pytest.approx(tv[key][j], rel=0.08), (key, j)
    names = {r["name"] for r in res.report}
    assert {"thrust_scale", "added_mass[0]", "quadratic_damping[5]"} <= names
    # the default model predicts this motion worse than the fitted one
    fit_err = sysid.prediction_errors(model, res.values, [rec], 30, 30)
    prior_err = sysid.prediction_errors(model, model.parameter_values(), [rec], 30, 30)
    assert fit_err["position_rms_m"] < 0.3 * prior_err["position_rms_m"]


def test_each_segment_s_start_position_is_fitted_against_its_measurement():
    """A segment's start position and velocity are variables of the fit: a start sample that is off (ArduSub SITL's
    EKF position is quantised to the GPS's 1.1 cm grid and at times held, docs/results/system-identification.md,
    "The set-up and the fit") costs its own residual, and does not move the segment's whole predicted path."""
    model = envs.make_model("bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters")
    pilot = envs.make_model("bluerov2_6dof", frame="vectored_6dof")
    params = pilot.default_params([1], dtype=torch.float64)
    x = pilot.initial_state(torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states, inputs = [], []
    for _, a in dive_plan("vectored_6dof", 0)[200:221]:
        act = torch.tensor([[a[k] for k in pilot.action_names]], dtype=torch.float64)
        states.append(x[0])
        inputs.append(pilot.thruster_outputs(act)[0])
        x = pilot.step(x, act, params)
    st = torch.stack(states)
    x0, u, y = st[:1].clone(), torch.stack(inputs)[:20].unsqueeze(0), st[1:21].unsqueeze(0)
    off = torch.tensor([0.02, -0.011, 0.0], dtype=torch.float64)
    x0[:, 0:3] += off  # the start sample off by a GPS step or two
    par = sysid._Param(model, model.parameter_values())
    f = sysid._objective(model, par, x0, u, y, 6)
    true_start = torch.cat((st[0, 0:3], st[0, 7:10]))  # NED position, body velocity
    _, data, n = f(torch.cat((par.start(), true_start)))
    assert n == 20 * 9 + 3  # the steps' residuals and the start position's own
    assert float(data) == pytest.approx(0.5 * float((off / sysid.SIGMAS["position"]).square().sum()), rel=1e-6)
    anchored = torch.cat((x0[0, 0:3], st[0, 7:10]))  # the start where the sample says: every step pays the offset
    _, data_anchored, _ = f(torch.cat((par.start(), anchored)))
    assert float(data_anchored) > 15 * float(data)
    # the guess: the measured start position, the first two positions differenced (body frame)
    guess = sysid._initial_start(x0, y, 0.1)
    assert torch.equal(guess[0, 0:3], x0[0, 0:3])
    v_ned = (y[0, 1, 0:3] - x0[0, 0:3]) / 0.2
    assert torch.allclose(guess[0, 3:6], quat_rotate_inverse(x0[:, 3:7], v_ned.unsqueeze(0))[0])
    # the whole fit, its jackknife included, with the start position free and anchored (start_position=False)
    rec = sysid.Record(st, torch.stack(inputs), torch.ones(len(states), dtype=torch.bool), 0.1)
    for free in (True, False):
        res = sysid.fit(model, [rec], horizon=10, stride=1, iters=3, blocks=2, start_position=free)
        assert res.segments == 11 and math.isfinite(res.loss) and math.isfinite(res.chi2_reduced)
        assert all(r["std_jackknife"] is not None for r in res.report)


def test_accelerometer_term_is_the_model_s_own_specific_force():
    """An IMU simulated as the SITL bridge does (specific force at each 0.01 s physics step, averaged over the
    0.1 s step) gives, through :func:`sysid.measured_acceleration`, the acceleration :func:`sysid.model_acceleration`
    computes from the true states; predicted with the true vehicle the fit's accelerometer residual is that small,
    with the default's added masses it is not."""
    fine = envs.make_model("bluerov2_6dof", frame="vectored_6dof", parameters=str(TRUTH), dt=0.01)
    params = fine.default_params([1], dtype=torch.float64)
    x = fine.initial_state(torch.tensor([[0.0, 0.0, 10.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states, inputs, accels = [], [], []
    for _, a in dive_plan("vectored_6dof", 0)[:300]:
        act = torch.tensor([[a[k] for k in fine.action_names]], dtype=torch.float64)
        states.append(x[0])
        inputs.append(fine.thruster_outputs(act)[0])
        f = []
        for _ in range(10):  # deploy.sitl_bridge's specific force
            v0 = x[0, 7:10].clone()
            x = fine.step(x, act, params)
            down = fine.motion_features(x)[0, 6:9]
            f.append((x[0, 7:10] - v0) / fine.dt + torch.linalg.cross(x[0, 10:13], x[0, 7:10]) - 9.81 * down)
        accels.append(torch.stack(f).mean(0))
    st, valid = torch.stack(states), torch.ones(len(states), dtype=torch.bool)
    rec = sysid.Record(st, torch.stack(inputs), valid, 0.1, accel=torch.stack(accels))
    meas = sysid.measured_acceleration(rec)
    assert bool(torch.isnan(meas[-1]).all()) and bool(torch.isfinite(meas[:-1]).all())
    model_a = sysid.model_acceleration(st[:1], st[1:].unsqueeze(0), 0.1)[0]
    assert float((meas[:-1] - model_a).abs().max()) < 0.05  # m/s²: the trapezoid's error over 0.1 s
    assert float(meas.nan_to_num().abs().max()) > 1.0  # the plan moves it
    model = envs.make_model("bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters")
    x0, u, y, _, acc = sysid.segments([rec], 20, 10, accel=True)
    truth_vals = {k: torch.as_tensor(v, dtype=torch.float64).reshape(-1)
                  for k, v in load_parameter_file(TRUTH, "bluerov2_6dof").items()}
    default_am = dict(truth_vals, added_mass=torch.as_tensor(model.parameter_values()["added_mass"], dtype=torch.float64))
    rms = {}
    for name, vals in (("truth", truth_vals), ("default added mass", default_am)):
        pred = sysid.predict(model, vals, x0, u)
        rms[name] = float((sysid.model_acceleration(x0, pred, 0.1) - acc).square().mean().sqrt())
    assert rms["truth"] < 0.03 and rms["default added mass"] > 3 * rms["truth"], rms


def test_accelerometer_residuals_are_block_means_and_skip_what_is_not_measured():
    """The loss's accelerometer part: one residual per 0.5 s block and axis, the block's mean error over σ; a block
    with a step not measured contributes nothing and is not counted."""
    model = envs.make_model("bluerov2_6dof", frame="vectored_6dof", action_mode="thrusters")
    pilot = envs.make_model("bluerov2_6dof", frame="vectored_6dof")
    params = pilot.default_params([1], dtype=torch.float64)
    x = pilot.initial_state(torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    states, inputs = [], []
    for _, a in dive_plan("vectored_6dof", 0)[:40]:
        act = torch.tensor([[a[k] for k in pilot.action_names]], dtype=torch.float64)
        states.append(x[0])
        inputs.append(pilot.thruster_outputs(act)[0])
        x = pilot.step(x, act, params)
    st = torch.stack(states)
    x0, y = st[:1], st[1:21].unsqueeze(0)  # one segment of 20 steps: four blocks
    bias = torch.tensor([0.1, -0.05, 0.02], dtype=torch.float64)
    acc = sysid.model_acceleration(x0, y, 0.1) + bias
    r = sysid._residuals(model, y, y, x0, acc)
    assert r.shape == (1, 20 * 9 + 4 * 3)
    assert float(r[0, :180].abs().max()) == 0.0  # the states themselves: no error
    assert torch.allclose(r[0, 180:].reshape(4, 3), (-bias / sysid.SIGMAS["accel"]).expand(4, 3))
    acc[0, 7, 1] = math.nan  # step 7 lies in the second block: its sway residual drops out, and from the count
    r = sysid._residuals(model, y, y, x0, acc).reshape(-1)[180:].reshape(4, 3)
    assert float(r[1, 1]) == 0.0 and float(r[1, 0]) != 0.0 and float(r[0].abs().min()) > 0.0
    par = sysid._Param(model, model.parameter_values())
    _, _, n = sysid._objective(model, par, x0, torch.stack(inputs)[:20].unsqueeze(0), y, 0, acc)(par.start())
    assert n == 180 + 4 * 3 - 1  # the NaN's own block and axis: (block 1, sway) only


def test_accelerometer_windows_are_never_filled_across_a_gap():
    from torchsub.deploy.ardulog import DiveLog

    t = 0.1 * torch.arange(30, dtype=torch.float64)
    ts = torch.cat((torch.arange(0.0, 0.97, 0.04, dtype=torch.float64),
                    torch.arange(1.62, 3.2, 0.04, dtype=torch.float64)))  # a 0.66 s gap, 0.96 to 1.62 s
    log = DiveLog(t=t, pwm=torch.zeros(30, 16), quat=torch.zeros(30, 4), vel_ned=torch.zeros(30, 3),
                  pos_ned=torch.zeros(30, 3), gyro=torch.zeros(30, 3), valid=torch.ones(30, dtype=torch.bool), dt=0.1,
                  path="x", kind="bin", accel_times=ts, accel_raw=torch.ones(len(ts), 3, dtype=torch.float64))
    f = log.accel()
    ok = torch.isfinite(f).all(-1)
    assert bool(ok[:9].all()) and not bool(ok[9:17].any()) and bool(ok[17:].all())  # windows meeting the gap: NaN
    assert torch.allclose(f[ok], torch.ones_like(f[ok]))


def test_fit_reproduces_the_report_4dof_identification_from_a_tlog(tmp_path):
    """The report's 4-DOF model (with its disturbance) flown 120 s, logged as a .tlog, fitted from a prior at
    half the gains and twice the damping: gains and damping come back, and the disturbance's mean and spread."""
    from torchsub.deploy.fit import fit_logs

    t, states, axes = _sim_4dof(120, seed=3)
    tl = tmp_path / "dive.tlog"
    _write_tlog(tl, t, states, axes)
    prior = envs.make_model("bluerov2_4dof").parameter_values()
    prior["gain"] = [0.5 * g for g in prior["gain"]]
    prior["lin"] = [2 * v for v in prior["lin"]]
    pp = save_parameter_file(tmp_path / "prior.json", "bluerov2_4dof", prior, "test prior")
    res = fit_logs([tl], model="bluerov2_4dof", prior=str(pp), out=tmp_path / "fit.json", leads=(0.0,), iters=80,
                   blocks=3, progress=False)
    vals = load_parameter_file(tmp_path / "fit.json", "bluerov2_4dof")
    truth = envs.make_model("bluerov2_4dof").parameter_values()
    for j in range(4):
        assert vals["gain"][j] == pytest.approx(truth["gain"][j], rel=0.15), j
    for j in (0, 1, 3):  # surge, sway, yaw damping (heave's is not excited apart from the gain's share)
        assert vals["lin"][j] == pytest.approx(truth["lin"][j], rel=0.3), j
    cov = torch.tensor(vals["dist_cov"]).reshape(4, 4)
    true_cov = torch.tensor(truth["dist_cov"]).reshape(4, 4)
    assert torch.allclose(cov.diagonal().sqrt(), true_cov.diagonal().sqrt(), rtol=0.2)
    assert res["input_lead_s"] == 0.0 and len(res["report"]) == 19


def test_fit_bad_input(tmp_path):
    from torchsub.deploy.fit import fit_logs

    t, states, axes = _sim_4dof(40, idle=True)
    tl = tmp_path / "idle.tlog"
    _write_tlog(tl, t, states, axes)
    with pytest.raises(DeployError, match="too little excitation"):
        fit_logs([tl], model="bluerov2_4dof", out=None, leads=(0.0,), progress=False)
    with pytest.raises(DeployError, match="no dive logs"):
        fit_logs([], progress=False)
    with pytest.raises(DeployError, match="leads"):
        t, states, axes = _sim_4dof(40)
        _write_tlog(tl, t, states, axes)
        fit_logs([tl], model="bluerov2_4dof", out=None, leads=(-1.0,), progress=False)
    model = envs.make_model("bluerov2_6dof")  # pilot axes: the logs give motor outputs
    with pytest.raises(ValueError, match="action_mode='thrusters'"):
        sysid.fit(model, [])


def test_cli_fit_plan_prints_the_plan(capsys):
    from torchsub.cli import main

    main(["fit", "--plan", "--frame", "vectored_6dof", "--plan-seed", "2"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "torchsub-dive-plan/1" and doc["seed"] == 2 and doc["mode"] == "MANUAL"
    assert math.isclose(doc["seconds"], plan_duration(dive_plan("vectored_6dof", 2)))
    with pytest.raises(SystemExit):
        main(["fit"])  # no logs: a clear error, exit 2
    assert "give one or more dive logs" in capsys.readouterr().err


def test_fly_plan_records_a_tlog_over_udp_and_stops_on_a_lost_downlink(tmp_path):
    """`torchsub fly --record` against the MAVLink test vehicle (NOT ArduSub) over UDP: the .tlog carries the
    fit's streams at the asked 50 Hz and reads back; a downlink cut mid-plan stops it with neutral and a disarm."""
    import threading

    from torchsub.deploy.diveplan import fly_plan
    from torchsub.deploy.loopback import LoopbackVehicle

    plan = [(round(0.1 * k, 3), {"forward": 0.3 if 10 <= k < 40 else 0.0, "lateral": 0.0, "throttle": 0.0,
                                 "yaw": 0.2 if k >= 40 else 0.0}) for k in range(70)]
    tl = tmp_path / "dive.tlog"
    with LoopbackVehicle(model="bluerov2_4dof", model_options={"disturbance": False},
                         params={"JS_GAIN_DEFAULT": 1.0}) as vehicle:
        out = fly_plan(f"udpout:{vehicle.address[0]}:{vehicle.address[1]}", plan, record=tl)
    assert out["rows"] == 71 and out["tlog"] == str(tl)  # the plan and the spool-up row before it
    log = read_log(tl)
    assert log.kind == "tlog" and log.duration_s > 5.0
    rate = log.counts["SERVO_OUTPUT_RAW"] / log.duration_s
    assert rate > 35, log.counts  # asked for 50 Hz
    assert float(log.outputs(6).abs().max()) > 0.2  # the forward step reached the motors
    with LoopbackVehicle(model="bluerov2_4dof", model_options={"disturbance": False}) as vehicle:
        threading.Timer(3.0, lambda: setattr(vehicle, "downlink", False)).start()
        with pytest.raises(DeployError, match="telemetry lost"):
            fly_plan(f"udpout:{vehicle.address[0]}:{vehicle.address[1]}", plan, telemetry_timeout_s=0.5)
        time.sleep(0.3)
        assert not vehicle.armed  # the plan's disarm reached it (the uplink still works)
