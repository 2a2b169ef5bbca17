"""Readings of the paper's open choices (docs/spec.md §A2), per-row in one batch, and the ablation runner."""

import dataclasses
import json
import math
import shutil
import subprocess

import pytest
import torch
from tensordict import TensorDict

from torchsub.envs.tasks.pipeline import TRACKS, VALIDATION_TRACKS, PipelineEnv
from torchsub.policies.paper import CACLA, SARSA, PaperConfig, Reading, parse_ablation, state_features
from torchsub.policies.paper_ablation import readings_from, table_markdown
from torchsub.policies.paper_experiment import CONVERGED_WINDOW, assess, make_learners, run_learners

EXE = shutil.which("torchsub")


def test_paper_validation_track_has_only_90_degree_turns_of_both_signs():
    pts = torch.tensor(TRACKS["paper_validation"])
    seg = pts[1:] - pts[:-1]
    heading = torch.atan2(seg[:, 1], seg[:, 0])
    turn = torch.rad2deg(torch.remainder(heading[1:] - heading[:-1] + math.pi, 2 * math.pi) - math.pi)
    assert torch.allclose(turn.abs(), torch.full_like(turn, 90.0)) and (turn > 0).any() and (turn < 0).any()
    extent = pts.max(0).values - pts.min(0).values
    assert (extent >= 15).all() and (extent <= 21).all()  # ~20 m x 20 m (paper Fig. 4)
    assert VALIDATION_TRACKS == ("paper_validation", "validation")


def test_readings_refuse_bad_values_and_parse_from_text():
    with pytest.raises(ValueError, match="sigma"):
        Reading(sigma="grad")
    with pytest.raises(ValueError, match="k_cap"):
        Reading(k_cap=1.5)
    with pytest.raises(ValueError, match="clip"):
        Reading(clip="yes")
    assert parse_ablation("camera=1.0,1.9") == ("camera", [1.0, 1.9])
    assert parse_ablation("clip=on,off") == ("clip", [True, False])
    for bad, msg in (("camera", "NAME="), ("foo=1", "unknown reading"), ("radius=big", "cannot read"), ("lost=never", "unknown value")):
        with pytest.raises(ValueError, match=msg):
            parse_ablation(bad)
    assert Reading().label() == "default" and Reading(camera=1.9, search="last_seen").label() == "camera=1.9,search=last_seen"


def test_ablation_readings_one_at_a_time_or_grid_without_duplicates():
    one = readings_from(["camera=1.0,1.9", "radius=2,3"])
    assert [r.label() for r in one] == ["default", "camera=1.9", "radius=2.0", "radius=3.0"]
    grid = readings_from(["camera=1.0,1.9", "radius=2,3"], grid=True)
    assert len(grid) == 5 and Reading(camera=1.9, radius=3.0) in grid  # the default plus 2 x 2
    base = Reading(search="last_seen")
    assert readings_from(["camera=1.9"], base=base)[1] == dataclasses.replace(base, camera=1.9)
    with pytest.raises(ValueError, match="twice"):
        readings_from(["camera=1.9", "camera=1.0"])


def test_env_options_per_row_equal_separate_envs():
    """One batch with a different radius, camera and search per row flies each row as its own env would."""
    opts = [dict(radius=2.0, camera_lateral=1.0, search="rotate"), dict(radius=3.0, camera_lateral=1.9, search="last_seen"),
            dict(radius=2.5, camera_lateral=1.0, search="last_seen")]
    mixed = PipelineEnv([3], track="validation", start_noise=0.0, max_steps=40, dtype=torch.float64,
                        **{k: [o[k] for o in opts] for k in opts[0]})
    singles = [PipelineEnv([1], track="validation", start_noise=0.0, max_steps=40, dtype=torch.float64, **o) for o in opts]
    td = mixed.reset()
    tds = [e.reset() for e in singles]
    for t in range(40):
        act = torch.full((3, 1), 0.6 if t < 6 else -0.2, dtype=torch.float64)  # steer off the pipe, then back
        td["action"] = act
        td = mixed.step(td)["next"]
        for i, (e, one) in enumerate(zip(singles, tds)):
            one["action"] = act[i:i + 1]
            tds[i] = e.step(one)["next"]
            assert torch.allclose(td["state"][i], tds[i]["state"][0], atol=1e-9)
            assert torch.equal(td["lost"][i], tds[i]["lost"][0])


def test_last_seen_search_flies_back_to_the_remembered_pipe_point():
    """Two vehicles lost 6 m east of the pipe, heading north: ``rotate`` turns in place, ``last_seen`` flies back."""
    env = PipelineEnv([2], track="analysis", start_noise=0.0, search=["rotate", "last_seen"], dtype=torch.float64)
    td = env.reset()
    assert td["seen"].all() and torch.allclose(td["last_seen"][:, 1], torch.zeros(2, dtype=torch.float64), atol=1e-9)
    point = torch.tensor([2.0, 0.0], dtype=torch.float64)
    td["state"] = torch.tensor([[0.0, 6.0, 0.0, 0.3, 0.0, 0.0]] * 2, dtype=torch.float64)
    td["lost"] = torch.ones(2, 1, dtype=torch.bool)
    td["last_seen"] = point.expand(2, 2).clone()
    for _ in range(10):
        td["action"] = torch.zeros(2, 1, dtype=torch.float64)  # ignored while lost
        td = env.step(td)["next"]
        assert td["lost"].all() and torch.equal(td["last_seen"], point.expand(2, 2))  # the target holds while lost
    d0 = math.hypot(2.0, 6.0)
    assert float((td["state"][1, 0:2] - point).norm()) < d0 - 1.0  # last_seen heads back (measured: 6.32 -> 4.68 m)
    assert float((td["state"][1, 0:2] - point).norm()) < float((td["state"][0, 0:2] - point).norm()) - 0.5  # rotate: 5.71 m
    assert abs(float(td["state"][0, 2])) > 0.5  # rotate turns
    # a vehicle that has never seen the pipe has no point to fly back to: it rotates
    td["seen"] = torch.zeros(2, 1, dtype=torch.bool)
    td["state"] = torch.tensor([[0.0, 6.0, math.pi / 2, 0.3, 0.0, 0.0]] * 2, dtype=torch.float64)
    td["action"] = torch.zeros(2, 1, dtype=torch.float64)
    nxt = env.step(td)["next"]
    assert torch.allclose(nxt["state"][0], nxt["state"][1])


def test_lost_masks_follow_the_reading():
    from torchsub.policies.paper_experiment import lost_masks

    # rows: a decision into a lost pipe, a search decision, an in-view decision; under terminal, bootstrap, ignore
    lost = torch.tensor([False, True, False])
    next_lost = torch.tensor([True, True, False])
    alive, ended = torch.ones(3, dtype=torch.bool), torch.zeros(3, dtype=torch.bool)
    out = {}
    for name in ("terminal", "bootstrap", "ignore"):
        b, i = torch.full((3,), name == "bootstrap"), torch.full((3,), name == "ignore")
        out[name] = [t.tolist() for t in lost_masks(b, i, alive, lost, next_lost, ended)]
    assert out["terminal"] == [[True, True, False], [True, False, True], [True, False, True]]
    assert out["bootstrap"] == [[False, False, False], [True, True, True], [True, False, True]]
    assert out["ignore"] == [[False, False, False], [False, False, True], [False, False, True]]


def _cacla(readings):
    L = len(readings)
    return CACLA(torch.full((L,), 0.5, dtype=torch.float64), torch.ones(L, dtype=torch.bool), 1764, readings=readings)


def test_cacla_readings_per_row_equal_separate_learners():
    readings = [Reading(), Reading(eq12="executed", k_cap=0.5), Reading(sigma="deg", clip=False)]
    obs = torch.tensor([[0.2, 2.0, -0.1, 0.3], [0.4, 1.0, 0.2, 0.25], [-0.5, 2.5, 0.0, 0.35]], dtype=torch.float64)
    f = state_features(obs)
    joint = _cacla(readings)
    singles = [_cacla([r]) for r in readings]
    for c in [joint, *singles]:
        c.trust.fill_(0.8)
    gen = torch.Generator().manual_seed(0)
    for step in range(5):
        a = joint.act(f, torch.full((3,), 0.3, dtype=torch.float64), 1.0, gen)
        td = TensorDict({"features": f, "next_features": f.flip(0), "reward": torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64),
                         "terminal": torch.tensor([False, True, False]), "active": torch.ones(3, dtype=torch.bool),
                         "action_rl": a["action_rl"], "action": a["action"], "supervisor_action": torch.full((3,), 0.3, dtype=torch.float64),
                         "k": a["k"]}, [3])
        joint.update(td)
        for i, c in enumerate(singles):
            c.update(td[i:i + 1])
    for i, c in enumerate(singles):
        for name in ("critic", "actor", "skew", "trust"):
            assert torch.allclose(getattr(joint, name)[i], getattr(c, name)[0]), (i, name)
    assert float(joint.values(f)["k"][1]) == pytest.approx(0.5)  # k capped at the reading's 0.5
    assert 0.8 < float(joint.values(f)["k"][0]) <= 1.0  # grew with the visits, up to the default cap


def test_sigma_units_and_clipping_shape_the_exploration():
    readings = [Reading(), Reading(sigma="deg"), Reading(sigma="action", clip=False)]
    c = CACLA(torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.bool), 1764, readings=readings)
    c.actor.fill_(1.4)  # A(s) = 1.4 rad everywhere, near the +90° limit
    f = state_features(torch.zeros(2000, 4, dtype=torch.float64)).unsqueeze(1).expand(-1, 3, -1)
    gen = torch.Generator().manual_seed(0)
    a = torch.stack([c.act(f[i], torch.zeros(3, dtype=torch.float64), 1.0, gen)["action_rl"] for i in range(2000)])
    assert float(a[:, 0].max()) <= math.pi / 2 and float(a[:, 0].std()) > 0.3  # radians, clipped
    assert float(a[:, 1].std()) == pytest.approx(math.radians(1.0), rel=0.15)  # degrees: exploration all but vanishes
    assert float(a[:, 2].max()) > math.pi / 2 + 0.5  # ×90°, not clipped before learning
    s = SARSA(2, 1764, readings=[Reading(), Reading(sigma="deg")])
    acts = torch.stack([s.act(f[i][:2], 1.0, gen)["action_rl"] for i in range(500)])
    assert float(acts[:, 0].std()) > 0.3 and float(acts[:, 1].std()) < 0.05


def test_lost_readings_decide_what_is_learnt_from_a_lost_pipe():
    """Two decisions into a lost pipe and one search decision, under each ``lost`` reading."""
    readings = [Reading(lost="terminal"), Reading(lost="bootstrap"), Reading(lost="ignore")]
    learners = make_learners(["cacla"], 1, PaperConfig(), readings)
    run = run_learners(learners, 3, "analysis", seed=0, progress=False)  # the three readings train side by side
    assert run["return"].shape == (3, 3) and learners.readings == readings
    # the update run_learners makes on a search decision (the pipe lost before and after it)
    c = learners.cacla
    before = {n: getattr(c, n).clone() for n in ("critic", "actor")}
    f = state_features(torch.tensor([[0.0, 0.0, 0.0, 0.3]] * 3, dtype=torch.float64))
    td = TensorDict({"features": f, "next_features": f, "reward": torch.full((3,), -100.0, dtype=torch.float64),
                     "terminal": torch.tensor([True, False, False]), "active": torch.tensor([False, True, False]),
                     "actor_active": torch.zeros(3, dtype=torch.bool), "action_rl": torch.zeros(3, dtype=torch.float64),
                     "action": torch.zeros(3, dtype=torch.float64), "supervisor_action": torch.zeros(3, dtype=torch.float64),
                     "k": torch.ones(3, dtype=torch.float64)}, [3])
    c.update(td)
    changed = [(getattr(c, "critic")[i] != before["critic"][i]).any().item() for i in range(3)]
    assert changed == [False, True, False]  # only "bootstrap" learns values on search decisions
    assert torch.equal(c.actor, before["actor"])  # the actor never learns from them


def _entry(lost: dict, returns: dict | None = None, sup=-20.0, heur=-30.0):
    E, n = 2 * CONVERGED_WINDOW, 3
    curves = {v: [[(-100.0 if l else -10.0)] * E for _ in range(n)] for v, l in lost.items()}
    if returns:
        for v, r in returns.items():
            curves[v] = [[r] * E for _ in range(n)]
    val = {"supervised_cacla_skew_22.5": {"accumulated_reward": [sup] * n, "accumulated_reward_20": [sup] * n, "lost_steps": [0] * n},
           "supervised_cacla_skew_22.5_blend_k": {"accumulated_reward": [sup] * n, "accumulated_reward_20": [sup] * n, "lost_steps": [0] * n},
           "heuristic_supervisor": {"accumulated_reward": [heur], "accumulated_reward_20": [heur], "lost_steps": [0]}}
    return {"curves": curves, "lost": {v: [[int(l)] * E for _ in range(n)] for v, l in lost.items()},
            "validation": {t: val for t in VALIDATION_TRACKS}, "label": "x"}


def test_assess_states_which_paper_results_hold():
    names = ["sarsa", "cacla", "cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45", "sup_cacla", "sup_cacla_skew_22.5"]
    paper = {v: v == "sarsa" for v in names}
    a = assess(_entry(paper, {"cacla": -50.0, "cacla_skew_11.25": -20.0, "cacla_skew_22.5": -20.0, "cacla_skew_45": -20.0}))
    assert a["fig5"] and a["fig6"] and a["table1"]["paper_validation"]["holds"]
    assert a["fig7"] and a["fig7_difference"] == 0  # equal curves: no difference
    b = assess(_entry({**paper, "sarsa": False, "cacla": True}, sup=-40.0))
    assert not b["fig5"] and not b["fig6"] and not b["table1"]["paper_validation"]["holds"]
    assert b["converged"]["cacla"] == 0 and b["converged"]["sarsa"] == 3


def test_table_markdown_has_one_row_per_reading():
    names = ["sarsa", "cacla", "cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45", "sup_cacla", "sup_cacla_skew_22.5"]
    early = {"cacla": -50.0, "cacla_skew_11.25": -20.0, "cacla_skew_22.5": -20.0, "cacla_skew_45": -20.0}
    rows = [{"label": lbl, "assessment": assess(_entry({v: v == "sarsa" for v in names}, early))} for lbl in ("default", "camera=1.9")]
    md = table_markdown(rows)
    assert md.count("\n") == 4 and "| camera=1.9 | yes | yes (yes) |" in md


@pytest.mark.learning
@pytest.mark.skipif(EXE is None, reason="torchsub console script not installed")
def test_paper_ablate_command_writes_the_table(tmp_path):
    out = tmp_path / "ablate"
    proc = subprocess.run([EXE, "paper", "--out", str(out), "--repeats", "1", "--episodes", "2", "--ablate", "camera=1.9",
                           "search=last_seen", "--quiet"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert [r["label"] for r in result["rows"]] == ["default", "camera=1.9", "search=last_seen"]
    assert (out / "ablation.png").stat().st_size > 10_000
    data = json.loads((out / "ablation.json").read_text())
    assert len(data["results"]) == 3 and all(len(e["curves"]["sarsa"][0]) == 2 for e in data["results"])
    assert "| camera=1.9 |" in (out / "ablation.md").read_text()
    bad = subprocess.run([EXE, "paper", "--out", str(out), "--ablate", "camera=wide"], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "cannot read 'wide'" in bad.stderr


def test_validate_reports_the_first_lost_decision_and_the_first_20():
    from torchsub.policies.paper_experiment import validate

    hard = validate(lambda td: torch.full((2,), math.pi / 2, dtype=torch.float64), "paper_validation", max_steps=30, batch=2)
    assert all(1 <= f <= 30 for f in hard["first_lost"]) and all(n >= 1 for n in hard["lost_steps"])
    # circling to starboard, it first loses the pipe after decision 20: nothing lost in the first 20
    assert hard["first_lost"] == [24, 24] and hard["lost_steps_20"] == [0, 0] and hard["lost_steps"][0] >= 1
    assert hard["accumulated_reward_20"][0] > hard["accumulated_reward"][0] + 90  # the whole run includes the h = -100
    heur = validate(lambda td: td["supervisor_action"].squeeze(-1), "analysis", max_steps=20, env_options={"camera_lateral": 1.9})
    assert heur["first_lost"] == [-1] and heur["accumulated_reward_20"] == heur["accumulated_reward"]
