"""``torchsub``: one console command, typed subcommands (tyro).

* ``torchsub envs``: the registry as JSON.
* ``torchsub rollout``: a classic controller (or random/zero actions) on a
  batch of episodes, evaluation JSON.
* ``torchsub train <task> --algo ... --out DIR``: train, write the run
  directory, print the final evaluation JSON with the training wall time.
* ``torchsub eval <run-dir>``: deterministic evaluation (and baselines on the
  same episodes) as JSON.
* ``torchsub plot <run-dir>``: trajectories of evaluation episodes and the
  learning curve as PNG.
"""

from __future__ import annotations

import os

# stdout carries the commands' JSON; TorchRL's own log lines go to stderr
os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")

import json  # noqa: E402
import sys
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Literal, Optional  # noqa: E402

import tyro  # noqa: E402

from torchsub.deploy import DeployError  # noqa: E402
from torchsub.deploy.runner import RunnerConfig  # noqa: E402
from torchsub.policies.configs import EnvConfig, TaskName, TrainConfig  # noqa: E402
from torchsub.envs.vehicles.bluerov2_6dof import DEFAULT_PARAMETERS  # noqa: E402


def _threads(n: int) -> None:
    import torch

    if n < 1:
        raise ValueError(f"--threads must be >= 1, got {n}")
    torch.set_num_threads(n)


def envs_cmd() -> None:
    """Print the registry (tasks, models, presets, rewards, Gymnasium ids) as JSON."""
    from torchsub import envs
    from torchsub.envs import gym as envs_gym
    from torchsub.envs.tasks.waypoint import PRESETS, REWARDS

    print(json.dumps({
        "tasks": envs.list_tasks(), "models": envs.list_models(),
        "presets": sorted(PRESETS), "rewards": sorted(REWARDS), "gymnasium_ids": sorted(envs_gym.GYM_IDS),
    }, indent=2))


def rollout_cmd(
    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = EnvConfig(),
    controller: Literal["report_pid", "random", "zero"] = "report_pid",
    episodes: int = 1000,
    seed: int = 0,
    threads: int = 1,
    plot: Optional[Path] = None,
) -> None:
    """Run a controller for one episode per batch element; print the evaluation JSON.

    Args:
        env: task and vehicle options.
        controller: 'report_pid' (the report's PID baseline), 'random' or 'zero' actions.
        episodes: number of episodes (all run as one batch).
        seed: seed of the env generator (and of the random controller).
        threads: torch CPU threads (set on purpose: the default count is 5-25x slower for small work on 2 cores).
        plot: write a trajectory PNG of the first episodes here.
    """
    import torch

    from torchsub.policies import make_controller
    from torchsub.policies.evaluate import episode_metrics, run_episodes

    _threads(threads)
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    start = time.perf_counter()
    e = env.make(episodes, seed)
    torch.manual_seed(seed)
    rollout = run_episodes(e, make_controller(controller, e))
    metrics = episode_metrics(rollout)
    metrics.update(controller=controller, task=env.task, model=env.model, preset=env.preset,
                   reward=e.reward_name, seed=seed, wall_time_s=round(time.perf_counter() - start, 3))
    if env.model == "bluerov2_6dof":
        metrics["frame"] = e.model.frame
    else:
        metrics["disturbance"] = e.model.disturbance
    if plot is not None:
        from torchsub.policies.plots import plot_waypoint_trajectories

        metrics["plot"] = str(plot_waypoint_trajectories(rollout, e.model, plot, title=f"{controller} on {env.model} ({env.preset})"))
    print(json.dumps(metrics, indent=2))


def train_cmd(
    task: tyro.conf.Positional[TaskName],
    out: Path,
    cfg: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig(),
    resume: bool = False,
    quiet: bool = False,
) -> None:
    """Train a policy; write the run directory; print the final evaluation JSON.

    Args:
        task: task name.
        out: run directory (created; must not hold a run unless --resume).
        cfg: the experiment (algorithm, frames, env, network, per-algorithm settings).
        resume: continue the run in --out from its last checkpoint (the saved config is used; --frames may be raised).
        quiet: no progress bar.
    """
    import dataclasses

    from torchsub.policies.train import train

    start = time.perf_counter()
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, task=task))
    metrics = train(cfg, out, resume=resume, progress=not quiet)
    metrics["run_dir"] = str(out)
    metrics["wall_time_s"] = round(time.perf_counter() - start, 2)  # training + evaluation + set-up
    print(json.dumps(metrics, indent=2))


def eval_cmd(
    run: tyro.conf.Positional[Path],
    episodes: int = 1000,
    seed: int = 12345,
    baselines: tuple[Literal["report_pid", "los", "attitude_pd", "supervisor"], ...] = (),
    preset: Optional[Literal["report", "report_code", "usbl"]] = None,
    estimate: bool = False,
    shapes: Optional[str] = None,
    trajectory: Optional[Literal["helix", "lemniscate", "square", "line"]] = None,
    manoeuvres: Optional[str] = None,
    rate: Optional[float] = None,
    current_max: Optional[float] = None,
    sensor_noise: Optional[float] = None,
    track: Optional[str] = None,
    perception: bool = False,
    parameters: Optional[str] = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    threads: int = 1,
) -> None:
    """Evaluate a run's deterministic policy over N episodes (one batch); baselines on the same episodes.

    Args:
        run: a run directory written by `torchsub train`, or a policy file written by `torchsub export` (.pt or its .json).
        episodes: number of evaluation episodes.
        seed: env seed: the same seed gives the same goals (and disturbances) to every controller.
        baselines: classic controllers to evaluate on the same episodes ('los' on the tracking task only,
            'attitude_pd' on the hydrobatics task only).
        preset: evaluate on another goal preset than the run was trained on.
        estimate: observe a navigation filter's estimate (simulated IMU, depth, USBL) instead of the true state.
        shapes: tracking runs: evaluate on these trajectory shapes (comma-separated) instead of the trained ones.
        trajectory: tracking runs: one shape; prints {"trajectory", "controllers": {policy, los, report_pid}} with
            completion, cross-track RMS and max, heading RMS and time for each, on the same episodes.
        manoeuvres: hydrobatics runs: evaluate these manoeuvres (comma-separated from roll, pitch, yaw).
        rate: hydrobatics runs: fix the reference's peak rate (rad/s) instead of the trained range.
        current_max: tracking and hydrobatics runs: evaluate in currents up to this (m/s) instead of the trained ones.
        sensor_noise: tracking runs: observation noise, a multiple of the nominal sensor model, instead of the trained one.
        track: pipeline_rov runs: evaluate on these pipelines (comma-separated names, or random) instead of the trained ones.
        perception: pipeline_rov runs: the OpenCV detector on rendered frames in the loop (slow: ~35 ms per vehicle and decision).
        parameters: evaluate on another vehicle: a parameter set or a parameter file (`torchsub fit` writes them).
        json_output: print one JSON object (otherwise a short summary).
        threads: torch CPU threads.
    """
    _threads(threads)
    options = dict(episodes=episodes, seed=seed, baselines=baselines, trajectory=trajectory, preset=preset,
                   estimate=estimate, shapes=shapes, manoeuvres=manoeuvres, rate=rate, current_max=current_max,
                   sensor_noise=sensor_noise, track=track, perception=perception, parameters=parameters)
    if run.is_file():  # an exported policy
        from torchsub.deploy.export import evaluate_exported

        result = evaluate_exported(run, **options)
    else:
        from torchsub.policies.reports import evaluate_run

        result = evaluate_run(run, **options)
    json_output = json_output or trajectory is not None
    if json_output:
        print(json.dumps(result, indent=2))
    else:
        rows = [("policy", result)] + list(result.get("baselines", {}).items())
        for name, m in rows:
            print(f"{name:>10}: success {m['success_rate']:.1%} (position only {m['success_rate_position_only']:.1%}), "
                  f"return {m['mean_return']:.1f} ± {m['std_return']:.1f}, length {m['mean_length']:.2f} ± {m['std_length']:.2f}"
                  f" over {m['episodes']} episodes")


def plot_cmd(run: tyro.conf.Positional[Path], episodes: int = 12, seed: int = 12345) -> None:
    """Render a run's evaluation trajectories (3-D path, goal, heading) and learning curve, or a flight log, as PNG.

    Args:
        run: a run directory written by `torchsub train`, or a flight log (.csv) written by `torchsub deploy --log`.
        episodes: evaluation episodes to draw.
        seed: env seed of those episodes.
    """
    import torch

    torch.set_num_threads(1)
    if run.is_file():  # a flight log written by `torchsub deploy --log`
        from torchsub.deploy.flightlog import plot_flight_log

        print(json.dumps({"flight": str(plot_flight_log(run))}, indent=2))
        return
    from torchsub.policies.reports import plot_run

    print(json.dumps(plot_run(run, episodes=episodes, seed=seed), indent=2))


def export_cmd(run: tyro.conf.Positional[Path], out: Path, onnx: bool = True, threads: int = 1) -> None:
    """Export a run's policy as TorchScript (+ ONNX) with a JSON manifest beside it; print the manifest summary.

    Args:
        run: a run directory written by `torchsub train`.
        out: the TorchScript file to write (.pt); the manifest goes to the same name with .json, ONNX to .onnx.
        onnx: also write ONNX (needs the 'onnx' extra); --no-onnx skips it.
        threads: torch CPU threads.
    """
    from torchsub.deploy.export import export_run, load_policy, policy_latency

    _threads(threads)
    manifest = export_run(run, out, onnx=onnx)
    module, _ = load_policy(out)
    print(json.dumps({
        "files": {k: str(out.with_name(v["path"])) for k, v in manifest["files"].items()},
        "manifest": str(out.with_suffix(".json")), "model": manifest["model"], "task": manifest["task"],
        "observation": manifest["observation"]["names"], "action": manifest["action"]["axes"],
        "control_rate_hz": manifest["control_rate_hz"], "check": manifest["check"],
        "onnx_max_abs_diff": manifest["files"].get("onnx", {}).get("max_abs_diff_vs_torchscript"),
        "latency_cpu_1_thread": policy_latency(module, manifest["observation"]["size"]),
    }, indent=2))


def deploy_cmd(
    policy: tyro.conf.Positional[Path],
    cfg: Annotated[RunnerConfig, tyro.conf.OmitArgPrefixes] = RunnerConfig(),
    goal: Optional[tuple[float, float, float, float]] = None,
    waypoints: Optional[Path] = None,
    trajectory: Optional[Literal["helix", "lemniscate", "square", "line"]] = None,
    size: float = 2.0,
    spacing: float = 0.5,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    """Fly an exported policy on ArduSub (or the test vehicle) over MAVLink; print the run summary JSON.

    A waypoint policy flies goals (--goal, --waypoints, or a path's points with --trajectory); a tracking policy
    flies its reference path from where the vehicle starts (--track SHAPE, default the first it trained on); a
    hydrobatics policy (Heavy frame, MANUAL) flies one manoeuvre where the vehicle starts (--manoeuvre roll|pitch|yaw,
    --manoeuvre-rate RAD_S, --manoeuvre-direction 1|-1); a pipeline policy follows the pipe its camera's frames show
    (--camera HOST:PORT, deploy.camera's datagrams; `torchsub sitl-bridge --camera` sends them on SITL).

    Args:
        policy: an exported policy (.pt, or its .json manifest).
        cfg: connection, rates, mode, arming, failsafe timeouts, log.
        goal: one goal: north east down (m) from where the vehicle is when flying starts, yaw (rad) absolute heading.
        waypoints: a file of goals, one 'north east down yaw' per line (same frame as --goal).
        trajectory: goals along a generated path (envs/trajectories.py), heading along the path.
        size: the trajectory's size (m): helix radius, lemniscate/square size, line length.
        spacing: metres between trajectory goals (keep within the policy's training goal distance).
        origin: NED offset (m) from the vehicle's start where the trajectory starts.
    """
    import signal

    import torch

    from torchsub.deploy.runner import Runner, read_goals

    torch.set_num_threads(1)
    if sum(x is not None for x in (goal, waypoints, trajectory)) > 1:
        raise DeployError("give one of --goal N E D YAW, --waypoints FILE or --trajectory SHAPE (a tracking policy: "
                          "none, it follows its reference path, --track SHAPE)")
    goals = []  # none: a tracking policy's own path (the runner refuses a waypoint policy without goals)
    if goal is not None:
        goals = [goal]
    elif waypoints is not None:
        goals = read_goals(waypoints)
    elif trajectory is not None:
        from torchsub.envs.trajectories import trajectory as make_trajectory

        key = {"helix": "radius", "line": "length"}.get(trajectory, "size")
        wp = make_trajectory(trajectory, spacing=spacing, **{key: size})
        wp[:, :3] += torch.tensor(origin, dtype=wp.dtype)
        # the path's first point is the vehicle's start itself unless --origin moves the path away from it
        goals = [tuple(row) for row in (wp[1:] if not any(origin) else wp).tolist()]
    runner = Runner(policy, goals, cfg)
    signal.signal(signal.SIGTERM, lambda *_: runner.stop())
    summary = runner.run()
    print(json.dumps(summary, indent=2))
    if summary.get("ended") == "vehicle_disarmed":  # the summary is printed; the exit status says the flight failed
        raise SystemExit(1)


def sitl_bridge_cmd(
    host: str = "127.0.0.1",
    port: int = 9002,
    frame: Literal["vectored", "vectored_6dof"] = "vectored",
    parameters: str = DEFAULT_PARAMETERS,
    thrust_curve: Literal["von_benzon_2022", "ardusub_sitl"] = "von_benzon_2022",
    current: tuple[float, float, float] = (0.0, 0.0, 0.0),
    start_depth: float = 0.0,
    hold_start: bool = True,
    duration: Optional[float] = None,
    camera: Optional[str] = None,
    camera_track: Literal["analysis", "mirror", "paper_validation", "validation"] = "paper_validation",
    camera_hz: float = 10.0,
    seabed_depth: float = 3.0,
) -> None:
    """Serve ArduPilot SITL's JSON physics protocol with the 6-DOF BlueROV2 (run `ardusub --model JSON` beside it).

    Args:
        host: address to listen on (loopback by default).
        port: UDP port (SITL sends to 9002, +10 per instance).
        frame: ArduSub frame: 'vectored' (FRAME_CONFIG 1, 6 motors) or 'vectored_6dof' (Heavy, 8).
        parameters: 6-DOF parameter set (torchsub, von_benzon_2022, wu_2018, einarsson_lipenitis_2020) or a parameter file (`torchsub fit` writes them).
        thrust_curve: T200 curve of the thrusters.
        current: ocean current, NED (m/s).
        start_depth: start (and reset) depth (m, down +).
        hold_start: hold the vehicle at its start pose until the first thrust (it would float up during SITL's boot).
        duration: stop after this many seconds (default: until Ctrl-C).
        camera: also render the vehicle's camera from the bridge's true pose and send the frames to this HOST:PORT
            (deploy.camera's datagrams; `torchsub deploy PIPELINE.pt --camera` receives them).
        camera_track: the pipeline the camera sees (envs.tasks.pipeline.TRACKS, NED from the bridge's origin).
        camera_hz: frames per second of SITL's clock.
        seabed_depth: the flat seabed's depth (m) under the pipeline.
    """
    import contextlib

    import torch

    from torchsub.deploy.sitl_bridge import SitlBridge

    torch.set_num_threads(1)
    bridge = SitlBridge(host, port, frame=frame, parameters=parameters, thrust_curve=thrust_curve, current=current,
                        start_position_ned=(0.0, 0.0, start_depth), hold_start=hold_start,
                        record_hz=50.0 if camera else 0.0)
    print(f"sitl-bridge: listening on udp {bridge.address[0]}:{bridge.address[1]} ({frame}); Ctrl-C to stop", file=sys.stderr)
    with contextlib.ExitStack() as stack:
        if camera:
            from torchsub.deploy.camera import CameraSimulator
            from torchsub.envs.tasks.pipeline import TRACKS

            cam_host, _, cam_port = camera.rpartition(":")
            if not cam_host or not cam_port.isdigit():
                raise DeployError(f"--camera must be HOST:PORT, got {camera!r}")

            def truth():
                rows = bridge.truth
                if len(rows) > 1000:
                    del rows[:-100]  # the camera needs the newest row only: bounded memory on a long session
                return (rows[-1][0], list(rows[-1][1:4]), list(rows[-1][4:7])) if rows else None

            stack.enter_context(CameraSimulator(truth, (cam_host, int(cam_port)), TRACKS[camera_track], seabed_depth,
                                                rate_hz=camera_hz))
            print(f"sitl-bridge: camera frames of {camera_track} to udp {camera} at {camera_hz:g} Hz", file=sys.stderr)
        try:
            stats = bridge.serve(duration)
        except KeyboardInterrupt:
            stats = dict(bridge.stats)
        finally:
            bridge.sock.close()
    print(json.dumps(stats, indent=2))


def sitl_validate_cmd(
    policy: tyro.conf.Positional[Path],
    goals: int = 20,
    seed: int = 0,
    start_depth: float = 3.0,
    hold: float = 1.0,
    goal_timeout: float = 6.0,
    steps: bool = True,
    sitl: Optional[Path] = None,
    instance: int = 0,
    speedup: float = 1.0,
    pilot_input: Literal["rc_override", "manual_control"] = "rc_override",
    bridge_parameters: Optional[str] = None,
    plot: Optional[Path] = None,
    json_out: Optional[Path] = None,
) -> None:
    """Fly an exported 6-DOF waypoint policy over the same seeded goals in the batched sim and on ArduSub SITL; print JSON.

    Starts ArduSub SITL (--model JSON) and the physics bridge itself, in a temp dir; run it where SITL's TCP ports
    may listen (they bind every interface): a container, or inside a network namespace (e.g. ArduPilot's
    netns-run / `unshare -n`).

    Args:
        policy: an exported policy (.pt) trained on bluerov2_6dof (its manifest names the frame).
        goals: number of chained goals (each leg drawn from the policy's goal ball).
        seed: seed of the goal chain.
        start_depth: the bridge's start depth (m, down +).
        hold: hold each goal this long (s) before the next, in SITL and in the sim.
        goal_timeout: give up a leg after this long (s).
        steps: also run the pilot-axis step tests (forward, lateral, throttle, yaw at 0.5 and 1.0).
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL); its sub.parm/sub-6dof.parm beside it, or in the folder $ARDUSUB_DEFAULTS.
        instance: SITL instance (-I): MAVLink TCP 5760+10*i, physics UDP 9002+10*i.
        speedup: SITL --speedup (lockstep: the bridge's speed caps it).
        pilot_input: how the runner sends the pilot axes.
        bridge_parameters: the SITL vehicle's physics (a parameter set or file; default: the policy's own model's).
            The sim side always flies the policy's model, so a different vehicle here measures the sim-to-real gap.
        plot: write the sim-vs-SITL plot here (default: beside the policy, <name>.sitl-validate.png).
        json_out: also write the full result (paths included) to this file.
    """
    import torch

    from torchsub.deploy.validate import plot_validation, sitl_validate

    torch.set_num_threads(1)
    result = sitl_validate(policy, n_goals=goals, seed=seed, start_depth=start_depth, hold_s=hold,
                           goal_timeout_s=goal_timeout, steps=steps,
                           sitl_options={"binary": sitl, "instance": instance, "speedup": speedup},
                           runner_options={"pilot_input": pilot_input}, bridge_parameters=bridge_parameters)
    png = plot_validation(result, plot or Path(policy).with_suffix(".sitl-validate.png"))
    if json_out is not None:
        json_out.write_text(json.dumps(result))
    brief = {"overall": result["overall"], "flight": result["flight"], "plot": str(png),
             "legs": [{k: v for k, v in leg.items() if not k.endswith("_path")} for leg in result["legs"]],
             "steps": [{k: v for k, v in s.items() if k not in ("sitl", "model")} for s in result["steps"]],
             "wall_time_s": result["wall_time_s"]}
    print(json.dumps(brief, indent=2))


def sitl_hydro_cmd(
    policy: tyro.conf.Positional[Path],
    manoeuvres: Optional[str] = None,
    rate: Optional[float] = None,
    direction: Literal[1, -1] = 1,
    start_depth: float = 4.0,
    sitl: Optional[Path] = None,
    instance: int = 0,
    speedup: float = 1.0,
    pilot_input: Literal["rc_override", "manual_control"] = "rc_override",
    bridge_parameters: Optional[str] = None,
    plot: Optional[Path] = None,
    json_out: Optional[Path] = None,
) -> None:
    """Fly an exported hydrobatics policy's manoeuvres on ArduSub SITL (Heavy frame, MANUAL) and the same in the sim.

    Run inside a network namespace (netns-run), as the other sitl-* commands. Prints JSON.

    Args:
        policy: an exported hydrobatics policy (.pt) trained on bluerov2_6dof, frame vectored_6dof.
        manoeuvres: comma-separated manoeuvres to fly, in order: roll (barrel roll), pitch (loop), yaw (spin);
            default those it trained on.
        rate: the reference's peak rate (rad/s); default the middle of the trained range.
        direction: the revolution's sign about the body axis.
        start_depth: the bridge's start depth (m, down +); each flight starts where the last ended.
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I): MAVLink TCP 5760+10*i, physics UDP 9002+10*i.
        speedup: SITL --speedup (lockstep: the bridge's speed caps it).
        pilot_input: how the runner sends the pilot axes (manual_control: roll and pitch in its s/t extensions; SITL
            then boots at JS_GAIN_DEFAULT 1, the authority the policy trained with).
        bridge_parameters: the SITL vehicle's physics (a parameter set or file; default: the policy's own model's).
        plot: write the rotation/tilt/drift plot here (default: beside the policy, <name>.sitl-hydro.png).
        json_out: also write the full result (time series included) to this file.
    """
    import torch

    from torchsub.deploy.validate import plot_hydro_validation, sitl_hydro

    torch.set_num_threads(1)
    result = sitl_hydro(policy, manoeuvres=manoeuvres.split(",") if manoeuvres else None, rate=rate,
                        direction=direction, start_depth=start_depth,
                        sitl_options={"binary": sitl, "instance": instance, "speedup": speedup},
                        runner_options={"pilot_input": pilot_input}, bridge_parameters=bridge_parameters)
    png = plot_hydro_validation(result, plot or Path(policy).with_suffix(".sitl-hydro.png"))
    if json_out is not None:
        json_out.write_text(json.dumps(result))
    brief = {**{k: v for k, v in result.items() if k != "manoeuvres"}, "plot": str(png),
             "manoeuvres": {n: {k: v for k, v in r.items() if not k.endswith("_series")}
                            for n, r in result["manoeuvres"].items()}}
    print(json.dumps(brief, indent=2))


def sitl_nav_cmd(
    policy: tyro.conf.Positional[Path],
    minutes: float = 5.0,
    seed: int = 0,
    usbl_seed: int = 0,
    start_depth: float = 4.0,
    goal_timeout_s: Optional[float] = None,
    fixed_legs: bool = False,
    accel_walk: float = 0.05,
    sitl: Optional[Path] = None,
    instance: int = 0,
    speedup: float = 1.0,
    bridge_parameters: Optional[str] = None,
    plot: Optional[Path] = None,
    json_out: Optional[Path] = None,
) -> None:
    """Fly a 6-DOF waypoint policy on ArduSub SITL on this package's navigation filter (IMU, depth, USBL over UDP).

    Run inside a network namespace (netns-run), as the other sitl-* commands. Prints JSON: the filter's error
    against the bridge's truth, the raw USBL fixes' and the autopilot EKF's for comparison, the goals reached,
    and each goal scored on the truth by the sim's episode rules (``true_success_rate``, beside ``torchsub eval
    RUN --estimate``'s success rate).

    Args:
        policy: an exported waypoint policy (.pt) trained on bluerov2_6dof.
        minutes: how long to fly on the filter, on SITL's clock (after the EKF's ~45 s alignment).
        seed: the goal chain's seed.
        usbl_seed: the simulated USBL's noise seed.
        start_depth: the bridge's start depth (m, down +); the depth sensor is calibrated at it.
        goal_timeout_s: give up a goal not reached within this long (s) and fly to the next; default the policy's
            episode (its ``max_steps`` decisions: 15 s for the ``usbl`` preset, 5 s for ``report_code``).
        fixed_legs: fly each goal for the whole of ``goal_timeout_s`` (the sim's episode) instead of going on when
            the estimate says it has arrived: the legs' success on the truth then compares with ``eval --estimate``.
        accel_walk: the filter's acceleration random-walk density (m/s²/√Hz; the runner's --accel-walk).
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I): MAVLink TCP 5760+10*i, physics UDP 9002+10*i, USBL UDP 27000+10*i.
        speedup: SITL --speedup (lockstep: the bridge's speed caps it).
        bridge_parameters: the SITL vehicle's physics (a parameter set or file; default: the policy's own model's).
        plot: write the estimate-vs-truth plot here (default: beside the policy, <name>.sitl-nav.png).
        json_out: also write the full result (the per-decision trace included) to this file.
    """
    import torch

    from torchsub.deploy.validate import plot_nav_validation, sitl_nav

    torch.set_num_threads(1)
    result = sitl_nav(policy, minutes=minutes, seed=seed, usbl_seed=usbl_seed, start_depth=start_depth,
                      goal_timeout_s=goal_timeout_s, fixed_legs=fixed_legs, sitl_options={"binary": sitl, "instance": instance, "speedup": speedup},
                      runner_options={"accel_walk": accel_walk}, bridge_parameters=bridge_parameters)
    png = plot_nav_validation(result, plot or Path(policy).with_suffix(".sitl-nav.png"))
    if json_out is not None:
        json_out.write_text(json.dumps(result))
    print(json.dumps({**{k: v for k, v in result.items() if k != "trace"}, "plot": str(png)}, indent=2))


def sitl_pipe_cmd(
    policy: tyro.conf.Positional[Path],
    track: Literal["analysis", "mirror", "paper_validation", "validation"] = "paper_validation",
    camera_hz: float = 10.0,
    water: Literal["clear", "coastal_3C", "coastal_5C", "turbid_9C"] = "clear",
    sitl: Optional[Path] = None,
    instance: int = 0,
    speedup: float = 1.0,
    no_perception_sim: bool = False,
    out: Optional[Path] = None,
) -> None:
    """Fly an exported BlueROV2 pipeline policy along a pipeline on ArduSub SITL, camera in the loop; print JSON.

    A simulated camera renders the vehicle's view from the bridge's truth and sends the frames over UDP
    (deploy.camera); the runner detects the pipe in each and flies the policy on them (deploy.pipefollow). The same
    policy flies the same pipeline in the sim, with the camera's exact geometry and with rendered frames through the
    same detector. Run inside a network namespace (netns-run), as the other sitl-* commands.

    Args:
        policy: an exported pipeline_rov policy (.pt).
        track: the pipeline (envs.tasks.pipeline.TRACKS; the validation ones were never trained on).
        camera_hz: the camera's frame rate (frames per second of SITL's clock).
        water: the rendered water (perception.render.WATER).
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I): MAVLink TCP 5760+10*i, physics UDP 9002+10*i, camera UDP 27100+10*i.
        speedup: SITL --speedup (lockstep: the bridge's speed caps it).
        no_perception_sim: skip the sim's flight with rendered frames (about 40 ms per decision).
        out: directory for result.json, the plot (flight.png) and the frame strip (strip.png); default beside the
            policy, <name>.sitl-pipe/.
    """
    import cv2
    import torch

    from torchsub.deploy.validate import plot_pipe_validation, sitl_pipe

    torch.set_num_threads(1)
    result = sitl_pipe(policy, track=track, camera_hz=camera_hz, water=water, perception_sim=not no_perception_sim,
                       sitl_options={"binary": sitl, "instance": instance, "speedup": speedup})
    out = out or Path(policy).with_suffix(".sitl-pipe")
    out.mkdir(parents=True, exist_ok=True)
    strip = result.pop("strip")
    if strip is not None:
        cv2.imwrite(str(out / "strip.png"), strip)
        result["strip_png"] = str(out / "strip.png")
    result["plot"] = str(plot_pipe_validation(result, out / "flight.png"))
    (out / "result.json").write_text(json.dumps(result))
    print(json.dumps({k: v for k, v in result.items() if not k.endswith("_ne")}, indent=2))


def sitl_track_cmd(
    policy: tyro.conf.Positional[Path],
    shapes: Optional[str] = None,
    start_depth: float = 4.0,
    sitl: Optional[Path] = None,
    instance: int = 0,
    speedup: float = 1.0,
    pilot_input: Literal["rc_override", "manual_control"] = "rc_override",
    bridge_parameters: Optional[str] = None,
    repeats: int = 1,
    plot: Optional[Path] = None,
    json_out: Optional[Path] = None,
) -> None:
    """Fly an exported 6-DOF tracking policy along each shape on ArduSub SITL and the same flights in the sim; print JSON.

    Run inside a network namespace (netns-run), as the other sitl-* commands.

    Args:
        policy: an exported tracking policy (.pt) trained on bluerov2_6dof.
        shapes: comma-separated shapes to fly, in order (default: those it trained on).
        start_depth: the bridge's start depth (m, down +); each flight starts where the last ended.
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I): MAVLink TCP 5760+10*i, physics UDP 9002+10*i.
        speedup: SITL --speedup (lockstep: the bridge's speed caps it).
        pilot_input: how the runner sends the pilot axes.
        bridge_parameters: the SITL vehicle's physics (a parameter set or file; default: the policy's own model's).
        repeats: fly each shape this many times; its figures are pooled over the flights (a short path's RMS over a
            few dozen decisions moves by more than 10 % from one flight to the next).
        plot: write the reference-vs-flight plot here (default: beside the policy, <name>.sitl-track.png).
        json_out: also write the full result (paths included) to this file.
    """
    import torch

    from torchsub.deploy.validate import plot_tracking_validation, sitl_track

    torch.set_num_threads(1)
    result = sitl_track(policy, shapes=shapes.split(",") if shapes else None, start_depth=start_depth,
                        sitl_options={"binary": sitl, "instance": instance, "speedup": speedup},
                        runner_options={"pilot_input": pilot_input}, bridge_parameters=bridge_parameters, repeats=repeats)
    png = plot_tracking_validation(result, plot or Path(policy).with_suffix(".sitl-track.png"))
    if json_out is not None:
        json_out.write_text(json.dumps(result))
    brief = {**{k: v for k, v in result.items() if k != "shapes"}, "plot": str(png),
             "shapes": {n: {k: v for k, v in r.items() if not k.endswith("_ned")} for n, r in result["shapes"].items()}}
    print(json.dumps(brief, indent=2))


def sitl_modes_cmd(
    frame: Literal["vectored", "vectored_6dof"] = "vectored_6dof",
    rates: tuple[float, ...] = (40.0, 400.0),
    start_depth: float = 3.0,
    settle: float = 25.0,
    sitl: Optional[Path] = None,
    instance: int = 0,
    plot: Optional[Path] = None,
    json_out: Optional[Path] = None,
) -> None:
    """Fly the same stick steps in ArduSub STABILIZE and ALT_HOLD on SITL and through the batched autopilot layer; print JSON.

    Starts ArduSub SITL (--model JSON) and the physics bridge itself, in a temp dir; run it inside a network
    namespace (netns-run) where SITL's TCP ports must not listen on other interfaces.

    Args:
        frame: ArduSub frame (FRAME_CONFIG 1 vectored, 2 vectored_6dof).
        rates: controller rates of the batched layer to compare (Hz); the first is plotted.
        start_depth: the bridge's start depth (m, down +).
        settle: SITL seconds to wait for the EKF before arming.
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I).
        plot: the side-by-side plot (default sitl-modes-<frame>.png).
        json_out: also write the full result (traces included) here.
    """
    import torch

    from torchsub.deploy.modes import plot_modes, sitl_modes

    torch.set_num_threads(1)
    result = sitl_modes(frame, rates=rates, start_depth=start_depth, settle_s=settle,
                        sitl_options={"binary": sitl, "instance": instance})
    png = plot_modes(result, plot or Path(f"sitl-modes-{frame}.png"))
    if json_out is not None:
        json_out.write_text(json.dumps(result))
    brief = {"frame": frame, "plot": str(png), "wall_time_s": result["wall_time_s"],
             "modes": {m: {k: v for k, v in r.items() if k != "trace"} for m, r in result["modes"].items()}}
    # (the full result, with the recorded flight, goes to --json-out)
    print(json.dumps(brief, indent=2))


def fit_cmd(
    logs: tyro.conf.Positional[tuple[Path, ...]] = (),
    model: Literal["bluerov2_6dof", "bluerov2_4dof"] = "bluerov2_6dof",
    frame: Literal["vectored", "vectored_6dof"] = "vectored_6dof",
    prior: Optional[str] = None,
    out: Path = Path("fitted.json"),
    validate: tuple[Path, ...] = (),
    horizon: Optional[int] = None,
    stride: Optional[int] = None,
    iters: int = 400,
    blocks: int = 5,
    dt: float = 0.1,
    predict_s: float = 5.0,
    plan: bool = False,
    plan_seed: int = 0,
    plot: Optional[Path] = None,
    inputs: Literal["mean", "sample"] = "mean",
    leads: Optional[tuple[float, ...]] = None,
    accel: bool = True,
    threads: int = 1,
) -> None:
    """Fit the vehicle model to ArduSub dive logs (.bin DataFlash, .tlog telemetry, or both); write a parameter file; print JSON.

    With --plan: print the excitation dive plan (MANUAL_CONTROL sticks at 10 Hz) instead, to fly first
    (`torchsub fly-plan`, or `torchsub sitl-dive` on SITL).

    Args:
        logs: dive logs to fit (.bin, .tlog, or DIVE.bin+DIVE.tlog: the states from the DataFlash log, the motor
            outputs from the same flight's telemetry at its faster rate; several are fitted together).
        model: the model to fit: bluerov2_6dof (from motor outputs) or bluerov2_4dof (the report's model, from pilot axes).
        frame: 6-DOF thruster frame of the vehicle that flew the logs (and of --plan).
        prior: start and prior values: a parameter set or file (default the model's own).
        out: the parameter file to write (envs.make(..., parameters=PATH), torchsub train/sitl-bridge --parameters).
        validate: held-out logs: open-loop prediction errors of the fitted and of the prior model on them.
        horizon: steps per segment (default 20 = 2 s for the 6-DOF model, 1 for the 4-DOF model).
        stride: steps between segment starts (default 3; 1 for the 4-DOF model).
        iters: L-BFGS iterations of the fit (envs.sysid.ITERS; the lead scans' short fits run 50).
        blocks: jackknife blocks for the uncertainty (0: Hessian only).
        dt: the log's resampling step and the model's control period (s).
        predict_s: the --validate prediction horizon (s).
        plan: print the dive plan and exit.
        plan_seed: seed of the plan's random section (another seed: a held-out dive).
        plot: also plot the held-out predictions against the log here (PNG; needs --validate).
        inputs: each model step's input: the logged outputs' mean over the step, or their sample at its start.
        leads: input leads to scan (s; the logged outputs moved this much earlier, negative later; default
            deploy.fit.LEADS); the fit uses the one with the least loss.
        accel: also fit the accelerometer's acceleration where every log has one (6-DOF; --no-accel: the states alone).
        threads: torch CPU threads.
    """
    _threads(threads)
    from torchsub.deploy.fit import fit_logs, plan_json

    if plan:
        if logs:
            raise ValueError("--plan prints the dive plan; give logs without --plan to fit them")
        print(json.dumps(plan_json(frame if model == "bluerov2_6dof" else "vectored", plan_seed)))
        return
    if not logs:
        raise ValueError("give one or more dive logs (.bin or .tlog) to fit, or --plan for the dive to fly first")
    result = fit_logs(list(logs), model=model, frame=frame, prior=prior, out=out, validate=list(validate),
                      horizon=horizon, stride=stride, iters=iters, blocks=blocks, dt=dt, predict_s=predict_s, plot=plot,
                      inputs=inputs, accel=accel, **({"leads": leads} if leads is not None else {}))
    print(json.dumps(result, indent=2))


def fly_plan_cmd(
    plan: tyro.conf.Positional[Path],
    connect: str = "udpout:127.0.0.1:14550",
    telemetry_timeout: float = 1.0,
    record: Optional[Path] = None,
) -> None:
    """Fly a dive plan (`torchsub fit --plan > plan.json`) in MANUAL over MAVLink on the wall clock; neutral and disarm at the end.

    Set JS_GAIN_DEFAULT 1 on the vehicle first (MANUAL_CONTROL is scaled by the joystick gain); log on the
    vehicle (DataFlash, LOG_DISARMED 0 logs while armed) or record the telemetry (.tlog) with your ground station.

    Args:
        plan: the plan JSON printed by `torchsub fit --plan`.
        connect: pymavlink URL of the vehicle.
        telemetry_timeout: stop (neutral, disarm) when nothing arrives for this long (s).
        record: also record the telemetry as a .tlog here (the streams the fit needs are requested at 50 Hz; fit it
            as DIVE.bin+THIS.tlog with the vehicle's DataFlash log).
    """
    from torchsub.deploy.diveplan import fly_plan, read_plan

    print(json.dumps(fly_plan(connect, read_plan(plan), telemetry_timeout_s=telemetry_timeout, record=record)))


def sitl_dive_cmd(
    out: tyro.conf.Positional[Path],
    frame: Literal["vectored", "vectored_6dof"] = "vectored_6dof",
    seed: int = 0,
    parameters: str = DEFAULT_PARAMETERS,
    start_depth: float = 15.0,
    sitl: Optional[Path] = None,
    instance: int = 0,
) -> None:
    """Fly the dive plan on ArduSub SITL (the bridge running --parameters); keep ArduSub's own .bin log at OUT, the telemetry beside it.

    Run inside a network namespace (netns-run), as the other sitl-* commands.

    Args:
        out: where to copy SITL's DataFlash log (the pilot link's .tlog goes beside it, OUT with suffix .tlog).
        frame: ArduSub frame.
        seed: the plan's seed (another seed: a held-out dive).
        parameters: the SITL vehicle's physics: a parameter set or file.
        start_depth: the bridge's start depth (m, down +).
        sitl: the ArduSub SITL executable (default: $ARDUSUB_SITL).
        instance: SITL instance (-I).
    """
    import torch

    from torchsub.deploy.diveplan import record_dive_sitl

    torch.set_num_threads(1)
    print(json.dumps(record_dive_sitl(out, frame=frame, seed=seed, parameters=parameters, start_depth=start_depth,
                                      sitl_options={"binary": sitl, "instance": instance})))


def test_vehicle_cmd(
    host: str = "127.0.0.1",
    port: int = 14550,
    model: Literal["bluerov2_4dof", "bluerov2_6dof"] = "bluerov2_4dof",
    frame: Optional[Literal["vectored", "vectored_6dof"]] = None,
    disturbance: Optional[bool] = None,
    start_depth: float = 0.0,
    duration: Optional[float] = None,
    seed: int = 0,
) -> None:
    """Run the MAVLink test vehicle (NOT ArduSub: see deploy/loopback.py) on our physics, as a UDP server.

    Args:
        host: address of its UDP server socket (loopback by default).
        port: its UDP port; connect the runner with --connect udpout:HOST:PORT.
        model: vehicle model.
        frame: 6-DOF only: thruster frame.
        disturbance: 4-DOF only: the identified disturbance (default on).
        start_depth: start depth (m, down +).
        duration: stop after this many seconds (default: until Ctrl-C).
        seed: seed of the disturbance noise.
    """
    import torch

    from torchsub.deploy.loopback import LoopbackVehicle

    torch.set_num_threads(1)
    options = EnvConfig(model=model, frame=frame, disturbance=disturbance).model_options()
    vehicle = LoopbackVehicle(host, port, model=model, model_options=options, seed=seed,
                              start_position_ned=(0.0, 0.0, start_depth)).start()
    print(f"test-vehicle: {model} on udp {vehicle.address[0]}:{vehicle.address[1]}; Ctrl-C to stop", file=sys.stderr)
    try:
        end = None if duration is None else time.monotonic() + duration
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.stop()
    print(json.dumps({"events": [vars(e) for e in vehicle.events], "rejected": vehicle.rejected,
                      "bad_packets": vehicle.bad_packets, "position_ned": vehicle.navigation()["position_ned"]}, indent=2))


def paper_cmd(out: Path, repeats: int = 5, episodes: int = 500, seed: int = 0, ppo_frames: int = 300_000,
              reading: tuple[str, ...] = (), ablate: tuple[str, ...] = (), grid: bool = False, quiet: bool = False) -> None:
    """Run the paper's experiments (docs/spec.md §A5): Fig. 5-7 learning curves, Table 1 on both validation tracks; print the summary JSON.

    The summary lists the reading run (every choice the paper leaves open, and its value) and which of the
    paper's results hold under it. With ``--ablate``, runs the experiment under many readings in one batch
    instead, and writes the readings-against-results table (ablation.md, ablation.json, ablation.png).

    Args:
        out: output directory (table1.json, curves.json, fig5/6/7.png, paper_validation.png, validation.png, summary.json, ppo/).
        repeats: independent repeats of every learner (paper: 5); all run as one batch.
        episodes: training episodes per phase (paper: 500).
        seed: seed of the env and the exploration noise.
        ppo_frames: PPO training frames for the comparison (0 skips PPO; never run with --ablate).
        reading: NAME=value changes to the default reading (e.g. camera=1.9 search=last_seen); names: sigma, clip, eq12,
            lost, k_cap, widths, radius, camera, search.
        ablate: NAME=v1,v2,... per reading to vary (e.g. camera=1.0,1.9 radius=2,3), one at a time from the base reading.
        grid: with --ablate, every combination of the values instead of one at a time.
        quiet: no progress bars.
    """
    import dataclasses

    import torch

    from torchsub.policies.paper import DEFAULT_READING, parse_ablation

    torch.set_num_threads(1)
    if ppo_frames < 0:
        raise ValueError(f"--ppo-frames must be >= 0, got {ppo_frames}")
    changes = {}
    for spec in reading:
        name, values = parse_ablation(spec, "--reading")
        if name in changes:
            raise ValueError(f"--reading names {name!r} twice")
        if len(values) != 1:
            raise ValueError(f"--reading takes one value per name (NAME=value), got {spec!r}; use --ablate to vary it")
        changes[name] = values[0]
    base = dataclasses.replace(DEFAULT_READING, **changes)
    if ablate:
        from torchsub.policies.paper_ablation import run_ablation

        result = run_ablation(out, ablate, base=base, grid=grid, repeats=repeats, episodes=episodes, seed=seed,
                              progress=not quiet)
        print(result.pop("table"), file=sys.stderr)
        print(json.dumps(result, indent=2))
        return
    if grid:
        raise ValueError("--grid needs --ablate")
    from torchsub.policies.paper_experiment import run_paper

    print(json.dumps(run_paper(out, repeats=repeats, episodes=episodes, seed=seed, ppo_frames=ppo_frames,
                               progress=not quiet, reading=base), indent=2))


def perception_bench_cmd(frames: int = 20, seconds: float = 600.0, seed: int = 0,
                         json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """Detector accuracy on rendered frames (per water type and altitude) and the navigation filter's figures.

    Args:
        frames: rendered frames per water type and altitude (and as many empty-seabed frames per water type).
        seconds: length of the estimator's simulated survey (s).
        seed: seed of poses, sensor noise and rendering.
        json_output: print one JSON object (otherwise a short summary).
    """
    import numpy as np

    from torchsub.perception_bench import detector_bench, estimator_bench

    if frames < 1 or seconds < 60:
        raise ValueError(f"--frames must be >= 1 and --seconds >= 60, got {frames}, {seconds}")
    start = time.perf_counter()
    det = detector_bench(frames=frames, seed=seed)
    est = estimator_bench(seconds=seconds, seed=seed)
    per = det["per_condition"]

    def pooled(key, cond):
        vals = [v[key] for k, v in per.items() if cond(k) and v.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    result = {
        "endpoint_error_median_m": per.get("clear@2m", {}).get("endpoint_error_median_m"),
        "endpoint_error_p95_m": per.get("clear@2m", {}).get("endpoint_error_p95_m"),
        "detection_rate": pooled("detection_rate", lambda k: not k.endswith("empty")),
        "false_positive_rate": pooled("false_positive_rate", lambda k: k.endswith("empty")),
        "fps": round(det["fps"], 1),
        "usbl_rmse_m": round(est["usbl_rmse_m"], 3), "estimate_rmse_m": round(est["estimate_rmse_m"], 3),
        "outliers_rejected": est["outliers_rejected"], "outliers": est["outliers"],
        "note": "endpoint errors at top level: clear water, 2 m altitude; detection/false-positive rates: mean over conditions",
        "per_condition": per, "estimator": est, "wall_time_s": round(time.perf_counter() - start, 1),
    }
    if json_output:
        print(json.dumps(result, indent=2))
    else:
        for k, v in per.items():
            print(f"{k:>18}: {v}")
        print({k: result[k] for k in ("fps", "usbl_rmse_m", "estimate_rmse_m", "outliers_rejected", "outliers")})


def perception_demo_cmd(out: Path, water: Literal["clear", "coastal_3C", "coastal_5C", "turbid_9C"] = "clear",
                        altitude: float = 2.0, decisions: int = 20, seed: int = 0) -> None:
    """Render a flight along a pipeline with detections (strip.png, flight.avi) and plot the filter vs raw USBL (estimate.png).

    Args:
        out: output directory.
        water: water type of the rendered frames.
        altitude: altitude above the seabed (m).
        decisions: flight length (1 s decisions of the paper's AUV, flown by the heuristic supervisor).
        seed: seed of the rendering noise and the sensors.
    """
    from torchsub.perception_demo import estimate_plot, flight_strip

    if decisions < 1:
        raise ValueError(f"--decisions must be >= 1, got {decisions}")
    print(json.dumps({"flight": flight_strip(out, water, altitude, decisions, seed=seed), "estimator": estimate_plot(out, seed=seed)},
                     indent=2))


def main(argv: list[str] | None = None) -> None:
    commands = {
        "envs": envs_cmd,
        "rollout": rollout_cmd,
        "train": train_cmd,
        "eval": eval_cmd,
        "plot": plot_cmd,
        "export": export_cmd,
        "deploy": deploy_cmd,
        "sitl-bridge": sitl_bridge_cmd,
        "sitl-validate": sitl_validate_cmd,
        "sitl-track": sitl_track_cmd,
        "sitl-pipe": sitl_pipe_cmd,
        "sitl-hydro": sitl_hydro_cmd,
        "sitl-nav": sitl_nav_cmd,
        "sitl-modes": sitl_modes_cmd,
        "sitl-dive": sitl_dive_cmd,
        "fit": fit_cmd,
        "fly-plan": fly_plan_cmd,
        "test-vehicle": test_vehicle_cmd,
        "paper": paper_cmd,
        "perception-bench": perception_bench_cmd,
        "perception-demo": perception_demo_cmd,
    }
    try:
        tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="torchsub")
    except (ValueError, OSError, DeployError) as exc:  # OSError: a port in use, an unwritable path, a missing file  # bad values, missing runs: one clear line, not a traceback
        print(f"torchsub: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
