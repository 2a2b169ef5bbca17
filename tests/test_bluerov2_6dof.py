"""Physics invariants and ArduSub mixing of the 6-DOF BlueROV2 model."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from torchsub.envs.gnc import m2c
from torchsub.envs.vehicles.bluerov2_6dof import DEFAULT_PARAMETERS, GRAVITY, PARAMETER_SETS, BlueROV2_6DOF
from torchsub.envs.vehicles.thrusters import FRAMES, THRUST_CURVES, mix

F64 = torch.float64


def neutral(params):
    """Make buoyancy equal weight (neutral), keeping everything else."""
    params["volume"] = params["mass"] / params["rho"]
    return params


@pytest.mark.parametrize("parameters", sorted(PARAMETER_SETS))
def test_mass_matrix_is_symmetric_positive_definite(parameters):
    model = BlueROV2_6DOF(parameters=parameters)
    M = model.mass_matrix(model.default_params([2], dtype=F64))
    assert torch.allclose(M, M.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(M) > 0).all()


@pytest.mark.parametrize("parameters", sorted(PARAMETER_SETS))
def test_coriolis_vector_form_matches_m2c_and_does_no_work(parameters):
    model = BlueROV2_6DOF(parameters=parameters)
    params = model.default_params([64], dtype=F64)
    g = torch.Generator().manual_seed(0)
    nu = torch.randn(64, 6, generator=g, dtype=F64)
    m = params["mass"][0].item()
    MRB = torch.diag(torch.tensor([m, m, m, *params["inertia"][0].tolist()], dtype=F64))
    MA = torch.diag(params["added_mass"][0])
    c = PARAMETER_SETS[parameters].added_mass_coriolis  # C_A's scale (0: dropped, ours; 1: the published sets)
    C = m2c(MRB.expand(64, 6, 6), nu) + c * m2c(MA.expand(64, 6, 6), nu)
    # power of the Coriolis-centripetal forces is zero
    assert torch.allclose((nu.unsqueeze(-2) @ C @ nu.unsqueeze(-1)).squeeze(), torch.zeros(64, dtype=F64), atol=1e-9)
    # the model's vector form (no current, level attitude, no damping/restoring) equals -C(ν)ν / M
    p = params.clone()
    p["linear_damping"].zero_()
    p["quadratic_damping"].zero_()
    p["cob"].zero_()
    neutral(p)
    state = model.initial_state(torch.zeros(64, 3, dtype=F64), torch.zeros(64, dtype=F64), velocity=nu)
    xdot = model.derivative(state, torch.zeros(64, 6, dtype=F64), p)
    expected = -(C @ nu.unsqueeze(-1)).squeeze(-1) / (MRB + MA).diagonal()
    assert torch.allclose(xdot[:, 7:], expected, atol=1e-9)


@pytest.mark.parametrize("parameters", sorted(PARAMETER_SETS))
def test_kinetic_energy_decays_with_thrust_off_and_neutral_buoyancy(parameters):
    model = BlueROV2_6DOF(parameters=parameters)
    params = neutral(model.default_params([32], dtype=F64))
    params["cob"].zero_()  # no restoring moment either: pure damping + Coriolis
    g = torch.Generator().manual_seed(1)
    nu = torch.randn(32, 6, generator=g, dtype=F64) * 0.5
    state = model.initial_state(torch.zeros(32, 3, dtype=F64), torch.zeros(32, dtype=F64), velocity=nu)
    M = model.mass_matrix(params)

    def energy(s):
        v = s[:, 7:].unsqueeze(-1)
        return 0.5 * (v.transpose(-1, -2) @ M @ v).squeeze()

    e = energy(state)
    zero = torch.zeros(32, model.action_dim, dtype=F64)
    for _ in range(100):
        state = model.step(state, zero, params)
        e_next = energy(state)
        assert (e_next <= e + 1e-12).all()
        e = e_next
    assert (e < 0.05 * energy(model.initial_state(torch.zeros(32, 3, dtype=F64), torch.zeros(32, dtype=F64), velocity=nu))).all()


@pytest.mark.parametrize("frame", sorted(FRAMES))
def test_static_forward_thrust_reaches_the_expected_terminal_velocity(frame):
    model = BlueROV2_6DOF(frame=frame)
    params = neutral(model.default_params([1], dtype=F64))
    params["thruster_dz"] -= 0.011  # the horizontals moved into the CG's plane: pure surge, no pitch moment
    action = torch.zeros(1, model.action_dim, dtype=F64)
    action[0, 0] = 0.5
    tau_x = model.generalized_force(action, params)[0, 0].item()
    # four horizontal thrusters at 45°: X = 4·cos45·F(0.5)
    F = THRUST_CURVES["von_benzon_2022"](torch.tensor(0.5, dtype=F64)).item()
    assert tau_x == pytest.approx(4 * math.cos(math.pi / 4) * F, rel=1e-9)
    Xu, Xuu = 13.7, 141.0  # von Benzon 2022 Table A1
    u_expected = (-Xu + math.sqrt(Xu**2 + 4 * Xuu * tau_x)) / (2 * Xuu)
    state = model.initial_state(torch.zeros(1, 3, dtype=F64), torch.zeros(1, dtype=F64))
    for _ in range(400):
        state = model.step(state, action, params)
    assert state[0, 7].item() == pytest.approx(u_expected, rel=1e-4)
    assert state[0, 8:].abs().max().item() < 1e-9  # no sway/heave/rotation from pure surge


def test_net_buoyancy_makes_the_default_vehicle_rise_at_the_expected_rate():
    model = BlueROV2_6DOF()
    p = model.parameter_values()
    params = model.default_params([1], dtype=F64)
    net = (p["rho"] * p["volume"] - p["mass"]) * GRAVITY  # N upward
    Zw, Zww = p["linear_damping"][2], p["quadratic_damping"][2]
    w_expected = -(-Zw + math.sqrt(Zw**2 + 4 * Zww * net)) / (2 * Zww)
    state = model.initial_state(torch.zeros(1, 3, dtype=F64), torch.zeros(1, dtype=F64))
    for _ in range(300):
        state = model.step(state, torch.zeros(1, 4, dtype=F64), params)
    assert state[0, 9].item() == pytest.approx(w_expected, rel=1e-4)  # w < 0: rising in NED


def test_vehicle_drifts_with_the_current():
    model = BlueROV2_6DOF(current=(0.3, -0.2, 0.0))
    params = neutral(model.default_params([1], dtype=F64))
    state = model.initial_state(torch.zeros(1, 3, dtype=F64), torch.tensor([0.7], dtype=F64))
    for _ in range(600):
        state = model.step(state, torch.zeros(1, 4, dtype=F64), params)
    vel_ned = (state[0, :3] - model.step(state, torch.zeros(1, 4, dtype=F64), params)[0, :3]) / -model.dt
    np.testing.assert_allclose(vel_ned.numpy(), [0.3, -0.2, 0.0], atol=2e-3)


@pytest.mark.parametrize("frame", sorted(FRAMES))
def test_each_pilot_axis_produces_its_own_generalised_force(frame):
    model = BlueROV2_6DOF(frame=frame)
    params = model.default_params([model.action_dim], dtype=F64)
    params["thruster_dz"] -= 0.011  # horizontals in the CG's plane (their height's moment: test_thruster_height_moment)
    tau = model.generalized_force(0.5 * torch.eye(model.action_dim, dtype=F64), params)
    dof = {"forward": (0, 1), "lateral": (1, 1), "throttle": (2, -1), "yaw": (5, 1), "roll": (3, 1), "pitch": (4, 1)}
    for i, axis in enumerate(model.action_names):
        k, sign = dof[axis]
        assert sign * tau[i, k] > 1.0, (axis, tau[i])
        others = [j for j in range(6) if j != k and not (frame == "vectored" and axis == "throttle" and j == 4)]
        # vectored: the verticals sit 2.5 mm ahead of the CG (a pitch moment of 0.0025·F_z, docs/spec.md §D1)
        assert tau[i, others].abs().max() < 1e-9, (axis, tau[i])
        if frame == "vectored" and axis == "throttle":
            assert abs(tau[i, 4]) <= 0.0026 * abs(tau[i, 2]), tau[i]


def test_allocation_rank():
    assert torch.linalg.matrix_rank(FRAMES["vectored"].allocation()) == 5
    assert torch.linalg.matrix_rank(FRAMES["vectored_6dof"].allocation()) == 6


def test_ardusub_mixing_rules():
    v, h = FRAMES["vectored"], FRAMES["vectored_6dof"]
    # vectored: plain sum, clamped; forward limited by |throttle| on the coupled motors
    out = mix(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), v, v.axis_matrix().float())
    assert torch.allclose(out, torch.tensor([[-1.0, -1.0, 1.0, 1.0, 0.0, 0.0]]))
    out = mix(torch.tensor([[1.0, 0.0, 0.5, 0.0]]), v, v.axis_matrix().float())
    assert torch.allclose(out[0, :4], torch.tensor([-1.0, -1.0, 0.5, 0.5]))  # M3, M4 limited to 1 - |t|
    # 6dof: each group normalised by its largest magnitude when above 1
    out = mix(torch.tensor([[1.0, 1.0, 0.0, 1.0, 0.0, 0.0]]), h, h.axis_matrix().float())
    assert out[0, :4].abs().max() <= 1.0 and torch.allclose(out[0, :4].abs().max(), torch.tensor(1.0))
    assert torch.allclose(out[0, 0], torch.tensor(1.0 / 3.0))  # M1: (+1 yaw −1 fwd +1 lat)/3


def test_thruster_curve_dead_band_and_saturation():
    c = THRUST_CURVES["von_benzon_2022"]
    assert c(torch.tensor(0.05)).item() == 0.0
    assert c(torch.tensor(1.0)).item() == pytest.approx(30.4, abs=0.05)
    assert c(torch.tensor(3.0)).item() == c(torch.tensor(1.0)).item()
    assert c(torch.tensor(-1.0)).item() == pytest.approx(-30.4, abs=0.05)
    assert THRUST_CURVES["ardusub_sitl"](torch.tensor(0.5)).item() == pytest.approx(51.48 * 0.25)


def test_thruster_action_mode_and_batched_equals_single():
    model = BlueROV2_6DOF(frame="vectored_6dof", action_mode="thrusters")
    assert model.action_dim == 8
    g = torch.Generator().manual_seed(2)
    state = model.initial_state(torch.randn(6, 3, generator=g), torch.randn(6, generator=g), velocity=torch.randn(6, 6, generator=g) * 0.3)
    action = torch.rand(6, 8, generator=g) * 2 - 1
    batched = model.step(state, action, model.default_params([6]))
    for i in range(6):
        single = model.step(state[i], action[i], model.default_params([]))
        assert torch.allclose(batched[i], single, atol=1e-5)


def test_a_full_loop_passes_the_pitch_singularity_without_nan():
    model = BlueROV2_6DOF(frame="vectored_6dof", action_mode="thrusters")
    params = model.default_params([1], dtype=F64)
    state = model.initial_state(torch.zeros(1, 3, dtype=F64), torch.zeros(1, dtype=F64))
    pitch = torch.tensor([[0, 0, 0, 0, -1, -1, 1, 1]], dtype=F64)  # front and rear verticals opposed: full pitch torque
    for _ in range(200):
        state = model.step(state, pitch, params)
        assert torch.isfinite(state).all()
        assert abs(state[0, 3:7].norm().item() - 1.0) < 1e-9
    assert abs(model.euler(state)[0, 1].item()) > 0 and state[0, 11].abs().item() > 1.0  # pitching fast, well past 90°


def test_bad_options_name_the_bad_value():
    with pytest.raises(ValueError, match="frame 'x8'"):
        BlueROV2_6DOF(frame="x8")
    with pytest.raises(ValueError, match="parameters 'nope'"):
        BlueROV2_6DOF(parameters="nope")
    with pytest.raises(ValueError, match="substeps"):
        BlueROV2_6DOF(substeps=0)
    with pytest.raises(ValueError, match="current"):
        BlueROV2_6DOF(current=(float("nan"), 0.0, 0.0))


def test_default_substeps_are_accurate_against_a_fine_reference():
    """RK4 with the default 2 sub-steps vs 20 sub-steps, 5 s of bang-bang pilot commands."""
    def run(substeps):
        m = BlueROV2_6DOF(frame="vectored_6dof", substeps=substeps)
        p = m.default_params([32], dtype=F64)
        g = torch.Generator().manual_seed(0)
        x = m.initial_state(torch.zeros(32, 3, dtype=F64), torch.zeros(32, dtype=F64))
        for k in range(50):
            if k % 10 == 0:
                a = torch.sign(torch.rand(32, m.action_dim, generator=g, dtype=F64) - 0.5)
            x = m.step(x, a, p)
        return x

    err = (run(2)[:, :3] - run(20)[:, :3]).norm(dim=-1)
    assert err.max() < 0.01  # 1 cm after 5 s


def test_every_thruster_and_default_value_names_its_source():
    for frame in FRAMES.values():
        assert len(frame.sources) == frame.n_thrusters and all(frame.sources), frame.name
    ours = PARAMETER_SETS[DEFAULT_PARAMETERS]
    for key in ("mass", "volume", "inertia", "cob", "added_mass", "linear_damping", "quadratic_damping", "added_mass_coriolis"):
        assert ours.citations.get(key), key


def test_thruster_height_moment_is_dz_times_the_horizontal_force():
    model = BlueROV2_6DOF(frame="vectored_6dof")
    p = model.default_params([2], dtype=F64)
    p["thruster_dz"][1] += 0.05  # the second vehicle's thrusters 5 cm lower
    action = torch.tensor([[0.8, 0.3, 0.0, 0.0, 0.0, 0.0]] * 2, dtype=F64)
    tau = model.generalized_force(action, p)
    assert tau[1, 4] - tau[0, 4] == pytest.approx(0.05 * tau[0, 0].item(), rel=1e-9)  # pitch += dz·X
    assert tau[1, 3] - tau[0, 3] == pytest.approx(-0.05 * tau[0, 1].item(), rel=1e-9)  # roll −= dz·Y
    assert torch.equal(tau[1, :3], tau[0, :3])


def pitch_at_full_forward(parameters, frame="vectored", seconds=30.0):
    model = BlueROV2_6DOF(frame=frame, parameters=parameters)
    p = model.default_params([1], dtype=F64)
    x = model.initial_state(torch.zeros(1, 3, dtype=F64), torch.zeros(1, dtype=F64))
    a = torch.zeros(1, model.action_dim, dtype=F64)
    a[0, 0] = 1.0
    worst = 0.0
    for _ in range(int(seconds / model.dt)):
        x = model.step(x, a, p)
        worst = max(worst, abs(math.degrees(model.roll_pitch(x)[1].item())))
    return worst, x[0, 7].item()


def test_the_default_standard_frame_flies_level_at_full_forward_and_the_munk_moment_would_pitch_it_over():
    # docs/spec.md §D1: stock BlueROV2s fly full forward near level; ~15° is reported as a fault
    worst, u = pitch_at_full_forward(DEFAULT_PARAMETERS)
    assert worst < 15.0 and u > 0.6
    # the same hydrodynamics with Fossen's whole C_A and its 1 cm CoB (von Benzon's set as published) pitch over
    assert pitch_at_full_forward("von_benzon_2022")[0] > 45.0


def test_bad_physical_values_are_refused_with_one_line_naming_them(tmp_path):
    from torchsub import envs
    from torchsub.envs.vehicles.parameter_file import save_parameter_file

    values = BlueROV2_6DOF().parameter_values()
    with pytest.raises(ValueError, match=r"thruster_positions\[2\]"):
        envs.make("tracking", model="bluerov2_6dof", thruster_positions=((0.1, 0.1, 0.0),) * 2 + ((math.nan, 0, 0),) + ((0.1, 0.1, 0.0),) * 3)
    with pytest.raises(ValueError, match="6 .x, y, z. triples"):
        envs.make("tracking", model="bluerov2_6dof", thruster_positions=((0.1, 0.1, 0.0),) * 4)
    low = dict(values, cob=[0.0, 0.0, 0.02])  # the CoB 2 cm below the CG
    path = save_parameter_file(tmp_path / "low.json", "bluerov2_6dof", low, "test")
    with pytest.raises(ValueError, match="below the CG") as err:
        envs.make("tracking", model="bluerov2_6dof", parameters=str(path))
    assert "\n" not in str(err.value)
    env = envs.make("tracking", model="bluerov2_6dof", parameters=str(path), allow_cob_below_cg=True)
    assert env.params["cob"][0, 2].item() == pytest.approx(0.02)
    for key, bad in (("mass", -1.0), ("volume", 0.0)):
        path = tmp_path / f"{key}.json"
        path.write_text(json.dumps({"format": "torchsub-parameters/1", "model": "bluerov2_6dof", "source": "t",
                                    "values": dict(values, **{key: bad})}))
        with pytest.raises(ValueError, match=key):
            envs.make("tracking", model="bluerov2_6dof", parameters=str(path))
    params = BlueROV2_6DOF().default_params([4])
    params["mass"][2] = float("nan")
    with pytest.raises(ValueError, match="mass must be finite"):
        envs.make("waypoint", model="bluerov2_6dof", batch_size=[4], params=params)


def test_the_published_spread_draws_each_episode_inside_the_envelope():
    from torchsub import envs
    from torchsub.envs.vehicles.bluerov2_6dof import published_spread

    env = envs.make("tracking", model="bluerov2_6dof", batch_size=[256], spread=True, seed=3)
    env.reset()
    spread = published_spread("vectored")
    for key, (lo, hi, _) in spread.items():
        v = env.params[key].reshape(256, -1).double()
        assert (v >= torch.tensor(lo, dtype=F64) - 1e-6).all() and (v <= torch.tensor(hi, dtype=F64) + 1e-6).all(), key
    q = env.params["quadratic_damping"][:, 0]
    assert q.min() < 30.0 and q.max() > 100.0  # surge: 17.77 (Einarsson & Lipenitis) .. 141 (von Benzon)
    ratio = env.params["volume"] / env.params["mass"]
    assert torch.allclose(ratio, ratio[0].expand_as(ratio))  # buoyancy ratio kept
    again = envs.make("tracking", model="bluerov2_6dof", batch_size=[256], spread=True, seed=3)
    again.reset()
    assert torch.equal(again.params["quadratic_damping"], env.params["quadratic_damping"])  # seeded
    with pytest.raises(ValueError, match="no published spread"):
        envs.make("waypoint", model="bluerov2_4dof", spread=True)


def test_evaluating_a_spread_run_on_one_vehicle_turns_the_spread_off():
    from torchsub.policies.configs import EnvConfig
    from torchsub.policies.evaluate import eval_overrides

    assert eval_overrides("waypoint", parameters="wu_2018") == {"parameters": "wu_2018", "spread": False}
    assert eval_overrides("waypoint") == {}
    cfg = EnvConfig(model="bluerov2_6dof", spread=True)
    assert not dataclasses.replace(cfg, **eval_overrides("waypoint", parameters="wu_2018")).spread
