"""The SITL JSON physics bridge: packet layout, the reply format, and a loopback run playing SITL's side."""

import json
import math
import re
import socket
import struct

import pytest
import torch

from torchsub import envs
from torchsub.deploy.sitl_bridge import (
    MAGIC_16, MAGIC_32, SitlBridge, SitlPacketError, decode_servo_packet, encode_servo_packet, encode_state,
)
from torchsub.envs.vehicles.thrusters import FRAMES


def test_servo_packet_layout_is_sitls():
    pkt = struct.pack("<HHI16H", 18458, 1200, 7, *([1500] * 15 + [1900]))  # what SITL sends, byte for byte
    assert len(pkt) == 40 and pkt[:2] == (18458).to_bytes(2, "little")
    p = decode_servo_packet(pkt)
    assert (p.frame_rate, p.frame_count, p.pwm[0], p.pwm[15], len(p.pwm)) == (1200, 7, 1500, 1900, 16)
    assert encode_servo_packet(1200, 7, [1500] * 15 + [1900]) == pkt
    big = struct.pack("<HHI32H", 29569, 400, 2**32 - 1, *range(1100, 1132))
    assert len(big) == 72
    p = decode_servo_packet(big)
    assert (p.frame_rate, p.frame_count, p.pwm[31]) == (400, 2**32 - 1, 1131)
    assert encode_servo_packet(400, 2**32 - 1, list(range(1100, 1132))) == big
    assert MAGIC_16 == 18458 and MAGIC_32 == 29569


@pytest.mark.parametrize("data, match", [
    (b"\x00" * 39, "39 bytes"),
    (struct.pack("<HHI16H", 1234, 1200, 0, *([1500] * 16)), "magic 1234"),
    (struct.pack("<HHI32H", 18458, 1200, 0, *([1500] * 32)), "magic 18458 != 29569"),
    (struct.pack("<HHI16H", 18458, 0, 0, *([1500] * 16)), "frame_rate 0"),
])
def test_bad_servo_packets_are_refused(data, match):
    with pytest.raises(SitlPacketError, match=match):
        decode_servo_packet(data)


def test_state_reply_is_compact_json_between_newlines():
    raw = encode_state(1.5, [0.1, 0, 0], [0, 0, -9.81], [1, 2, 3], [0.5, 0, 0], [1, 0, 0, 0])
    text = raw.decode()
    assert text.startswith("\n") and text.endswith("\n") and " " not in text  # SITL parses with sscanf
    obj = json.loads(text)
    assert obj["timestamp"] == 1.5 and obj["imu"]["accel_body"] == [0, 0, -9.81]
    assert set(obj) == {"timestamp", "imu", "position", "velocity", "quaternion"} and set(obj["imu"]) == {"gyro", "accel_body"}
    assert re.search(r'"gyro":\[0\.1,0\.0,0\.0\]', text)


def _mix_pwm(frame: str, axis: int, value: float) -> list[int]:
    """ArduSub's output for one pilot axis alone: 1500 + 400·factor·value per motor."""
    col = FRAMES[frame].AXIS_ORDER.index(FRAMES[frame].axes[axis])
    return [round(1500 + 400 * value * f[col]) for f in FRAMES[frame].factors]


@pytest.mark.parametrize("frame", ["vectored", "vectored_6dof"])
def test_loopback_sitl_side_flies_the_vehicle_forward(frame):
    with SitlBridge(port=0, frame=frame, start_position_ned=(0.0, 0.0, 2.0)) as bridge:
        sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sitl.settimeout(2.0)

        def exchange(count, pwm, rate=400):
            sitl.sendto(encode_servo_packet(rate, count, pwm), bridge.address)
            return json.loads(sitl.recv(4096))

        n = len(FRAMES[frame].factors)
        rest = exchange(0, [1500] * n + [0] * (16 - n))
        assert rest["imu"]["accel_body"][2] == pytest.approx(-9.81, abs=0.15)  # gravity seen by the IMU, level
        assert rest["position"][2] == pytest.approx(2.0, abs=1e-3)
        fwd = _mix_pwm(frame, 0, 0.5)
        for k in range(1, 401):  # 1 s of SITL time at 400 Hz
            out = exchange(k, fwd)
        assert out["timestamp"] == pytest.approx(1.0 + 1 / 400, abs=1e-6)
        vn, ve, vd = out["velocity"]
        assert vn > 0.3 and abs(ve) < 0.05 and abs(vd) < 0.1, out["velocity"]
        assert out["position"][0] > 0.1
        q = out["quaternion"]
        assert math.isclose(sum(x * x for x in q), 1.0, rel_tol=1e-6)
        # a resend of the same frame is answered without stepping
        again = exchange(400, fwd)
        assert again == out and bridge.stats["duplicates"] == 1
        # a frame count that goes back is a SITL restart: back to the start pose
        reset = exchange(0, [1500] * n)
        assert bridge.stats["resets"] == 1 and reset["position"][0] == pytest.approx(0.0, abs=1e-4)
        # a garbage datagram gets no reply and is counted
        sitl.sendto(b"hello", bridge.address)
        with pytest.raises(socket.timeout):
            sitl.settimeout(0.3)
            sitl.recv(4096)
        assert bridge.stats["bad_packets"] == 1
        sitl.close()


def test_the_bridge_holds_the_start_pose_until_the_first_thrust():
    """Neutral PWM while SITL boots: the buoyant vehicle stays at its start (it would float up); thrust releases it."""
    bridge = SitlBridge(port=0, start_position_ned=(0.0, 0.0, 2.0))
    try:
        for k in range(400):  # 1 s of neutral at 400 Hz
            rest = json.loads(bridge.handle(encode_servo_packet(400, k, [1500] * 6)))
        assert rest["position"] == [0.0, 0.0, 2.0] and rest["timestamp"] == pytest.approx(1.0, abs=1e-6)
        free = SitlBridge(port=0, start_position_ned=(0.0, 0.0, 2.0), hold_start=False)
        for k in range(400):
            drift = json.loads(free.handle(encode_servo_packet(400, k, [1500] * 6)))
        free.sock.close()
        assert drift["position"][2] < 2.0 - 1e-3  # positively buoyant: it rises when not held
        for k in range(400, 800):
            moved = json.loads(bridge.handle(encode_servo_packet(400, k, _mix_pwm("vectored", 0, 0.5))))
        assert moved["position"][0] > 0.1 and not bridge.held
    finally:
        bridge.sock.close()


def test_bridge_state_agrees_with_the_model_it_wraps():
    """Stepping through the bridge equals stepping BlueROV2_6DOF in thruster mode at the same rate."""
    bridge = SitlBridge(port=0, start_position_ned=(0.0, 0.0, 2.0))
    try:
        pwm = _mix_pwm("vectored", 3, 0.6)  # yaw
        for k in range(200):
            bridge.handle(encode_servo_packet(200, k, pwm))
        model = envs.make_model("bluerov2_6dof", action_mode="thrusters", dt=1 / 200, substeps=1)
        p = model.default_params([1], dtype=torch.float64)
        s = model.initial_state(torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
        out = torch.tensor([[(v - 1500) / 400 for v in pwm]], dtype=torch.float64)
        for _ in range(200):
            s = model.step(s, out, p)
        assert torch.allclose(bridge.state, s, atol=1e-9)
        assert float(model.navigation(s)["body_rates"][0, 2]) > 0.3  # it spun
    finally:
        bridge.sock.close()


def test_the_vehicle_floats_at_the_surface_not_above_it():
    bridge = SitlBridge(port=0, start_position_ned=(0.0, 0.0, 0.05), hold_start=False)
    try:
        for k in range(400):
            reply = json.loads(bridge.handle(encode_servo_packet(100, k, [1500] * 6)))
        assert reply["position"][2] == 0.0 and reply["velocity"][2] >= 0.0
    finally:
        bridge.sock.close()


@pytest.mark.parametrize("name", ["bluerov2_4dof", "bluerov2_6dof"])
def test_navigation_round_trip(name):
    model = envs.make_model(name)
    g = torch.Generator().manual_seed(0)
    pos = torch.randn(64, 3, generator=g, dtype=torch.float64)
    vel = torch.randn(64, 3, generator=g, dtype=torch.float64)
    euler = (torch.rand(64, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([2.0, 2.0, 6.0], dtype=torch.float64)
    rates = torch.randn(64, 3, generator=g, dtype=torch.float64)
    if name == "bluerov2_4dof":  # level only: roll, pitch (and their rates) are not modelled
        euler[:, :2] = 0
        rates[:, :2] = 0
    nav = model.navigation(model.state_from_navigation(pos, vel, euler, rates))
    assert torch.allclose(nav["position_ned"], pos, atol=1e-9)
    assert torch.allclose(nav["velocity_ned"], vel, atol=1e-9)
    assert torch.allclose(nav["body_rates"], rates, atol=1e-9)
    assert torch.allclose(torch.remainder(nav["euler"] - euler + math.pi, 2 * math.pi) - math.pi, torch.zeros_like(euler), atol=1e-9)


# ------------------------------------------------------------------ trajectories (goals for the runner)
@pytest.mark.parametrize("shape, closed", [("lemniscate", True), ("square", True), ("helix", False), ("line", False)])
def test_trajectory_shapes(shape, closed):
    from torchsub.envs.trajectories import path_length, trajectory

    wp = trajectory(shape, spacing=0.25)
    assert wp.shape[-1] == 4 and torch.isfinite(wp).all()
    assert wp[0, :3].abs().max() < 1e-9  # starts at the origin
    steps = (wp[1:, :3] - wp[:-1, :3]).norm(dim=-1)
    # arc-length spacing: chords are at most the spacing, and at a square corner down to spacing/sqrt(2)
    assert steps[:-1].max() <= 0.25 + 1e-9 and steps[:-1].min() > 0.25 / math.sqrt(2) - 1e-6
    if closed:
        assert (wp[-1, :2] - wp[0, :2]).norm() < 1e-6  # closed curves close (in the horizontal plane)
    assert path_length(wp) > 5.0


def test_helix_pitch_and_radius_as_set():
    from torchsub.envs.trajectories import helix

    wp = helix(radius=2.0, turns=3.0, pitch=0.8, spacing=0.1)
    assert float(wp[-1, 2]) == pytest.approx(3 * 0.8, abs=1e-6)  # linear descent, pitch per turn
    centre = torch.tensor([0.0, 2.0], dtype=torch.float64)
    assert torch.allclose((wp[:, :2] - centre).norm(dim=-1), torch.full((len(wp),), 2.0, dtype=torch.float64), atol=1e-3)
    assert float(wp[1, 3]) == pytest.approx(0.0, abs=0.1)  # starts heading north, turning to starboard
    assert float(wp[5, 3]) > 0


def test_sitl_flights_wait_for_the_vehicle_to_level_between_them(monkeypatch):
    """`fly --target sitl`'s next flight starts only once the disarmed vehicle is level and still (its last one may have
    ended at the tilt limit); a vehicle that never levels is flown anyway after the timeout, not waited on forever."""
    import threading
    import time

    from torchsub.deploy import validate

    model = envs.make_model("bluerov2_6dof", frame="vectored")
    tilted = model.state_from_navigation(torch.zeros(1, 3), torch.zeros(1, 3), torch.tensor([[0.0, 0.5, 0.0]]),
                                         torch.zeros(1, 3))
    level = model.state_from_navigation(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3))

    class Bridge:
        pass

    b = Bridge()
    b.model, b.state = model, tilted
    threading.Timer(0.6, lambda: setattr(b, "state", level)).start()
    waited = validate._wait_level(b, "line", False, "test")
    assert 0.5 < waited < 2.0
    b.state = tilted
    monkeypatch.setattr(validate, "LEVEL_TIMEOUT_S", 0.3)
    t0 = time.monotonic()
    assert validate._wait_level(b, "line", False, "test") > 0.3 and time.monotonic() - t0 < 1.5
