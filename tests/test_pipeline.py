"""The paper's AUV, camera, reward, pipeline env, learners and the `paper` command (docs/spec.md §A)."""

import json
import math
import shutil
import subprocess

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchsub import envs
from torchsub.envs.tasks.pipeline import TRACKS, PipelineEnv, camera_view, pipeline_reward
from torchsub.envs.vehicles.auv_3dof import PaperAUV3DOF
from torchsub.policies.paper import CACLA, SARSA, PaperConfig, sigma_schedule, state_features
from torchsub.policies.paper_experiment import make_learners, run_learners

EXE = shutil.which("torchsub")


# ------------------------------------------------------------------ vehicle (docs/spec.md §A1)
def test_matrices_as_printed():
    m = PaperAUV3DOF()
    rho = torch.tensor([1.025], dtype=torch.float64)
    M = m.mass_matrix(rho)[0]
    expected = torch.tensor([[80 + 0.026 * 1.025, 0, 0], [0, 80 + 0.04 * 1.025, 0.0135 * 1.025],
                             [0, 0.0135 * 1.025, 10 + 0.0107 * 1.025]], dtype=torch.float64)
    assert torch.allclose(M, expected) and torch.allclose(M, M.T)
    nu = torch.tensor([[0.4, -0.2, 0.3]], dtype=torch.float64)
    for r in (1.025, 1025.0):
        C = m.coriolis(nu, torch.tensor([r], dtype=torch.float64))[0]
        assert torch.allclose(C, -C.T)  # skew-symmetric
        assert C[0, 2] == pytest.approx((0.04 * r - 80) * -0.2 + 0.0135 * r * 0.3)
        assert C[1, 2] == pytest.approx((80 - 0.026 * r) * 0.4)
    D = m.damping(nu, m.default_params([1], dtype=torch.float64)["D"])[0]
    assert D[0, 0] == pytest.approx(0.72 + 1.33 * 0.4 + 5.87 * 0.16)
    assert D[1, 2] == pytest.approx(7.5 + 0.845 * 0.2 + 3.45 * 0.3)
    assert D[2, 2] == pytest.approx(1.90 - 0.080 * 0.2 + 0.75 * 0.3)


@pytest.mark.parametrize("rho", [1.025, 1025.0])
def test_elementwise_dynamics_equal_the_matrix_form(rho):
    m = PaperAUV3DOF(rho=rho)
    p = m.default_params([64], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    s = torch.randn(64, 6, generator=g, dtype=torch.float64)
    tau = torch.randn(64, 3, generator=g, dtype=torch.float64)
    nu = s[:, 3:]
    M, C, D = m.mass_matrix(p["rho"]), m.coriolis(nu, p["rho"]), m.damping(nu, p["D"])
    ref = torch.linalg.solve(M, (tau - ((C + D) @ nu.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(m.derivative(s, tau, p)[:, 3:], ref, atol=1e-12)


def test_pd_controller_reaches_a_fixed_waypoint_and_stays_near_it():
    m = PaperAUV3DOF()
    p = m.default_params([1], dtype=torch.float64)
    s = torch.zeros(1, 6, dtype=torch.float64)
    wp = torch.tensor([[3.0, 0.0]], dtype=torch.float64)
    dist = []
    for _ in range(900):  # 90 s
        s = m.step(s, m.pd_force(s, wp, p), p)
        dist.append(float((s[0, :2] - wp[0]).norm()))
    t_reach = next(i for i, d in enumerate(dist) if d < 0.05) * m.dt
    assert t_reach < 30.0
    # the printed PD steers by the bearing to the waypoint: past it, it orbits it, boundedly
    assert max(dist[int(t_reach / m.dt):]) < 2.5


def test_waypoints_lie_on_the_circle_at_the_decision_angle():
    m = PaperAUV3DOF(radius=2.5)
    s = torch.tensor([[1.0, 2.0, 0.3, 0, 0, 0]])
    for a in (-math.pi / 2, 0.0, 0.7):
        wp = m.waypoint(s, torch.tensor([a]))[0]
        assert float((wp - s[0, :2]).norm()) == pytest.approx(2.5, abs=1e-5)
        assert math.atan2(float(wp[1] - 2.0), float(wp[0] - 1.0)) == pytest.approx(0.3 + a, abs=1e-5)


# ------------------------------------------------------------------ camera and reward (docs/spec.md §A2)
def _view(pose, track):
    vis, far, near = camera_view(torch.tensor([pose], dtype=torch.float64), torch.tensor([track], dtype=torch.float64))
    return bool(vis[0]), far[0].tolist(), near[0].tolist()


def test_camera_straight_pipe():
    vis, far, near = _view((0.0, 0.0, 0.0), ((-1, 0), (10, 0)))
    assert vis and far == pytest.approx([0.0, 3.0]) and near == pytest.approx([0.0, 0.0])
    vis, far, near = _view((0.0, 0.5, 0.0), ((-1, 0), (10, 0)))  # vehicle 0.5 m east: the pipe is to port
    assert far == pytest.approx([-0.5, 3.0]) and near == pytest.approx([-0.5, 0.0])


def test_camera_pipe_at_45_degrees():
    vis, far, near = _view((0.0, 0.0, 0.0), ((0, 0), (10, 10)))  # north-east: forward and to starboard
    assert vis and far == pytest.approx([1.0, 1.0]) and near == pytest.approx([0.0, 0.0])
    vis, far, near = _view((0.0, 0.0, math.pi / 4), ((0, 0), (10, 10)))  # heading along it
    assert far == pytest.approx([0.0, 3.0], abs=1e-9)


def test_camera_corner_in_view():
    vis, far, near = _view((1.5, 0.0, 0.0), TRACKS["analysis"])  # left turn 2 m ahead
    assert vis and far == pytest.approx([-1.0, 2.0]) and near == pytest.approx([0.0, 0.0])
    vis, far, near = _view((1.5, 0.0, 0.0), TRACKS["mirror"])  # right turn
    assert far == pytest.approx([1.0, 2.0])


def test_camera_pipe_out_of_view():
    vis, far, near = _view((0.0, 5.0, 0.0), ((-1, 0), (10, 0)))
    assert not vis and far == [0.0, 0.0] and near == [0.0, 0.0]
    vis, *_ = _view((0.0, 0.0, math.pi), ((1, 0), (10, 0)))  # pipe behind the vehicle
    assert not vis


def test_reward_on_known_states():
    assert pipeline_reward(0.3, 0.1, 0.2, 0.5, 0.4) == pytest.approx(0.3 - 0.01 - 0.04 - 0.01)
    env = PipelineEnv([1], track="analysis", start_noise=0.0, seed=0, dtype=torch.float64)
    td = env.reset()
    td["action"] = torch.zeros(1, 1, dtype=torch.float64)
    nxt = env.step(td)["next"]
    # on the pipe, heading along it, straight ahead, same action: the reward is the surge speed
    assert float(nxt["reward"]) == pytest.approx(float(nxt["state"][0, 3]), abs=1e-6)
    assert float(nxt["e_dist"]).__abs__() < 1e-9 and abs(float(nxt["e_angle"])) < 1e-9
    # lost pipe: h
    td = env.reset()
    td["state"][0, 1] = 6.0
    td["action"] = torch.zeros(1, 1, dtype=torch.float64)
    nxt = env.step(td)["next"]
    assert bool(nxt["lost"]) and float(nxt["reward"]) == -100.0 and nxt["observation"][0, :3].abs().sum() == 0


def test_pipeline_env_specs_and_registry():
    check_env_specs(envs.make("pipeline", batch_size=[4], track=["analysis", "mirror"], seed=0))
    with pytest.raises(ValueError, match="unknown track"):
        envs.make("pipeline", track="nowhere")
    with pytest.raises(ValueError, match="lost_penalty"):
        envs.make("pipeline", lost_penalty=5.0)
    with pytest.raises(ValueError, match="flies its own vehicle"):
        envs.make("pipeline", model="bluerov2_6dof")
    env = envs.make("pipeline", batch_size=[2], seed=0)
    td = env.reset()
    td["action"] = torch.zeros(2, 2)
    with pytest.raises(ValueError, match="expected"):
        env.step(td)


def test_supervisor_points_at_the_far_endpoint():
    env = PipelineEnv([1], track="analysis", start_noise=0.0, seed=0, dtype=torch.float64)
    s = torch.tensor([[1.5, 0.0, 0.0, 0.3, 0.0, 0.0]], dtype=torch.float64)
    view = env.view(s)
    assert float(view["supervisor_action"]) == pytest.approx(math.atan2(-1.0, 2.0))


# ------------------------------------------------------------------ learners (docs/spec.md §A3-A4)
def test_sigma_schedule_is_linear_from_1_to_0_01():
    cfg = PaperConfig()
    assert sigma_schedule(0, 500, cfg) == 1.0 and sigma_schedule(499, 500, cfg) == pytest.approx(0.01)
    assert sigma_schedule(250, 501, cfg) == pytest.approx(0.505)


def test_cacla_updates_only_on_positive_td_error_and_k_grows():
    cfg = PaperConfig()
    c = CACLA(torch.tensor([0.5, 0.0]), torch.tensor([True, False]), 1764, cfg)
    obs = torch.tensor([[0.0, 1.5, 0.0, 0.3], [0.0, 1.5, 0.0, 0.3]], dtype=torch.float64)
    f = state_features(obs)
    from tensordict import TensorDict

    td = TensorDict({"features": f, "next_features": f, "reward": torch.tensor([1.0, -1.0], dtype=torch.float64),
                     "terminal": torch.tensor([False, False]), "active": torch.tensor([True, True]),
                     "action_rl": torch.tensor([0.3, 0.3], dtype=torch.float64),
                     "supervisor_action": torch.tensor([-0.2, -0.2], dtype=torch.float64),
                     "k": torch.tensor([0.0, 1.0], dtype=torch.float64)}, [2])
    c.update(td)
    v = c.values(f)
    assert v["k"][0] == pytest.approx(cfg.delta_k)  # k(s) grew by exactly Δk at the visited state
    assert v["skew"][0] == pytest.approx(0.5)  # and γ(s) by exactly Δγ
    assert td["delta"][0] > 0 and td["delta"][1] < 0
    assert v["mean"][1] == 0.0  # plain CACLA, δ < 0: actor unchanged
    assert v["mean"][0] < 0  # supervised with k = 0: pulled towards the supervisor (-0.2)
    assert v["skew"][0] > 0 and v["skew"][1] == 0.0  # δ > 0 with a > A: skew towards +; Δγ = 0: none
    assert v["k"][1] == 1.0  # plain CACLA: k ≡ 1
    # plain CACLA with δ > 0 moves the actor towards the explored action
    c2 = CACLA(torch.tensor([0.0]), torch.tensor([False]), 1764, cfg)
    td2 = TensorDict({"features": f[:1], "next_features": f[:1], "reward": torch.tensor([1.0], dtype=torch.float64),
                      "terminal": torch.tensor([True]), "active": torch.tensor([True]),
                      "action_rl": torch.tensor([0.3], dtype=torch.float64),
                      "supervisor_action": torch.tensor([-0.2], dtype=torch.float64),
                      "k": torch.tensor([1.0], dtype=torch.float64)}, [1])
    c2.update(td2)
    a = c2.values(f[:1])["mean"][0]
    assert 0.0 < a < 0.3 and a == pytest.approx(cfg.alpha_a * 0.3 * float((f[0] ** 2).sum()))


def test_sarsa_greedy_scan_and_update():
    s = SARSA(1, 1764)
    obs = torch.tensor([[0.0, 1.5, 0.0, 0.3]], dtype=torch.float64)
    f = state_features(obs)
    from tensordict import TensorDict

    for _ in range(20):  # reward 1 for a = +45°, nothing else
        td = TensorDict({"features": f, "next_features": f, "reward": torch.tensor([1.0], dtype=torch.float64),
                         "terminal": torch.tensor([True]), "active": torch.tensor([True]),
                         "action_rl": torch.tensor([math.pi / 4], dtype=torch.float64),
                         "next_action": torch.tensor([0.0], dtype=torch.float64)}, [1])
        s.update(td)
    greedy = s.act(f, 0.0, None, explore=False)["action"]
    assert float(greedy) == pytest.approx(math.pi / 4, abs=math.radians(9.01))
    assert s.scan.numel() == 21  # -90°..90° in 9° steps
    # the on-policy bootstrap: δ = r + γ Q(s', a') − Q(s, a) with a' the next action taken
    q_next = float(s.q(f, torch.tensor([math.pi / 4], dtype=torch.float64)))
    q_sa = float(s.q(f, torch.tensor([0.0], dtype=torch.float64)))
    td = TensorDict({"features": f, "next_features": f, "reward": torch.tensor([0.0], dtype=torch.float64),
                     "terminal": torch.tensor([False]), "active": torch.tensor([True]),
                     "action_rl": torch.tensor([0.0], dtype=torch.float64),
                     "next_action": torch.tensor([math.pi / 4], dtype=torch.float64)}, [1])
    s.update(td)
    assert float(td["delta"]) == pytest.approx(0.8 * q_next - q_sa)


@pytest.mark.learning
def test_small_budget_cacla_run_improves_the_return():
    """The first 150 episodes of a 500-episode trial of supervised CACLA (skew 22.5°), 2 repeats (about 26 s)."""
    learners = make_learners(["sup_cacla_skew_22.5"], 2, PaperConfig())
    run = run_learners(learners, 150, "analysis", seed=0, progress=False, schedule_episodes=500)
    returns = run["return"]
    assert returns.shape == (2, 150) and run["lost_steps"].shape == (2, 150)
    assert ((returns < -90) == (run["lost_steps"] > 0)).all()  # a lost decision costs h = -100
    early, late = float(returns[:, 10:30].mean()), float(returns[:, -20:].mean())
    assert late > early + 250, (early, late)  # measured here: about -680 -> -175 (seed 0), -616 -> -198 (seed 1)
    assert (learners.cacla.values(state_features(torch.tensor([[0.0, 3.0, 0.0, 0.3]], dtype=torch.float64)).double()
            .expand(2, -1))["k"] > 0).all()  # trust in the supervisor grew where the vehicle starts


@pytest.mark.learning
@pytest.mark.skipif(EXE is None, reason="torchsub console script not installed")
def test_paper_command_writes_table_and_figures(tmp_path):
    out = tmp_path / "paper"
    proc = subprocess.run([EXE, "paper", "--out", str(out), "--repeats", "1", "--episodes", "3", "--ppo-frames", "4096",
                           "--quiet"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    table = json.loads((out / "table1.json").read_text())
    for track in ("paper_validation", "validation"):
        for key in ("supervised_cacla_skew_22.5", "heuristic_supervisor", "ppo"):
            assert key in table[track] and math.isfinite(table[track][key]["accumulated_reward_mean"])
    for name in ("fig5", "fig6", "fig7", "validation", "paper_validation"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert set(summary["validation_tracks"]) == {"paper_validation", "validation"}
    assert any(d.startswith("camera = ") for d in summary["deviations"]) and set(summary["holds"]) >= {"fig5", "fig6", "fig7"}
    curves = json.loads((out / "curves.json").read_text())["curves"]
    assert set(curves) >= {"sarsa", "cacla", "cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45", "sup_cacla",
                           "sup_cacla_skew_22.5"}
    assert all(len(r) == 3 for v in curves.values() for r in v)
    assert summary["time_s"]["total"] > 0


def test_random_tracks_change_per_element_and_per_reset_only_where_reset():
    env = PipelineEnv([6], track="random", seed=3)
    check_env_specs(env)
    td = env.reset()
    t0 = env.tracks.clone()
    assert t0.shape == (6, 6, 2) and not torch.allclose(t0[0], t0[1])
    seg = (t0[:, 1:] - t0[:, :-1]).norm(dim=-1)
    assert (seg[:, 1:] >= 2.0 - 1e-5).all() and (seg[:, 1:] <= 5.0 + 1e-5).all()
    heading = torch.atan2((t0[:, 2:] - t0[:, 1:-1])[..., 1], (t0[:, 2:] - t0[:, 1:-1])[..., 0])
    prev = torch.atan2((t0[:, 1:-1] - t0[:, :-2])[..., 1], (t0[:, 1:-1] - t0[:, :-2])[..., 0])
    turn = torch.remainder(heading - prev + math.pi, 2 * math.pi) - math.pi
    assert (turn.abs() >= math.radians(30) - 1e-4).all() and (turn.abs() <= math.radians(90) + 1e-4).all()
    mask = torch.tensor([True, False, True, False, False, False]).unsqueeze(-1)
    td.set("_reset", mask)
    env.reset(td)
    assert not torch.allclose(env.tracks[0], t0[0]) and torch.equal(env.tracks[1], t0[1])
    mixed = PipelineEnv([4], track=["analysis", "random"], seed=0)
    mixed.reset()
    assert torch.equal(mixed.tracks[0, :4], torch.tensor(TRACKS["analysis"], dtype=torch.float32))
