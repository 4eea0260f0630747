"""The policy server end to end on loopback, with the real websocket stack."""

import os
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
import websockets.sync.client

from bridge.control.gains import profile
from bridge.data.schema import START_POSE
from bridge.errors import BridgeError, ConfigError
from bridge.policy.interface import PolicyOutput
from bridge.runtime.client import PolicyClient, RemotePolicy, ServerError
from bridge.runtime.scripted_policy import ScriptedPolicy
from bridge.runtime.server import PolicyServer, ServerConfig, check_bind, is_loopback

TOKEN = "s3cret-token"
# openpi-client 0.1.2 connects without a context manager; websockets 17 warns about that
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")


def WebsocketClientPolicy(*args, **kwargs):  # noqa: N802 - openpi-client's class
    """openpi-client's own client: required in CI (the dev set-up installs it), skipped elsewhere."""
    if os.environ.get("CI"):
        from openpi_client import websocket_client_policy as mod
    else:
        mod = pytest.importorskip("openpi_client.websocket_client_policy")
    return mod.WebsocketClientPolicy(*args, **kwargs)


class EchoPolicy:
    """Reports its own state: action row k = window position k; gate[0] = calls since reset."""

    metadata: dict = {}

    def __init__(self):
        self.calls = 0

    def fork(self):
        return EchoPolicy()

    def reset(self, seed=None):
        self.calls = 0

    def step(self, window, t):
        self.calls += 1
        pos = np.asarray(window["robot0_eef_pos"], dtype=np.float64)
        actions = np.zeros((len(pos), 7))
        actions[:, :3] = pos
        gate = np.zeros(len(pos), np.float32)
        gate[0] = self.calls
        return PolicyOutput(actions, t + 0.1 * np.arange(len(pos)), "base", gate, gate > 0.5, profile("teleop"))


def frame(k, x0=0.4, fps=30.0):
    return {
        "robot0_eef_pos": np.array([x0 + 0.001 * k, 0.0, 0.3], np.float32),
        "robot0_eef_rot_axis_angle": np.array([np.pi, 0.0, 0.0], np.float32),
        "robot0_gripper_width": np.array([0.08], np.float32),
        "timestamp": k / fps,
    }


@pytest.fixture(scope="module")
def scripted_server():
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0)) as srv:
        yield srv


@pytest.fixture(scope="module")
def echo_server():
    with PolicyServer(EchoPolicy(), ServerConfig(port=0)) as srv:
        yield srv


def test_openpi_client_drives_the_server_unchanged(scripted_server):
    client = WebsocketClientPolicy("127.0.0.1", scripted_server.port)
    meta = client.get_server_metadata()
    assert meta["server"] == "bridge-policy" and meta["protocol"] == "openpi-msgpack-numpy"
    assert meta["action_horizon"] == 24
    out = client.infer(frame(0))
    assert out["actions"].shape == (24, 7) and out["actions"].dtype == np.float32
    assert np.allclose(out["actions"][0, :3], frame(0)["robot0_eef_pos"])
    assert out["expert"] == "base"
    assert out["gate"].shape == (24,) and out["mask"].dtype == bool
    assert np.allclose(out["stiffness"], profile("high").stiffness)
    assert out["timestamps"][1] - out["timestamps"][0] == pytest.approx(0.1)
    assert 0 < out["server_timing"]["infer_ms"] < 1000


class SlowPolicy(ScriptedPolicy):
    def step(self, window, t):
        time.sleep(0.05)
        return super().step(window, t)


def test_server_timing_measures_the_policy_step():
    with PolicyServer(SlowPolicy(), ServerConfig(port=0)) as srv, PolicyClient(srv.url, port=None) as c:
        w0 = time.perf_counter()
        infer_ms = c.infer(frame(0))["server_timing"]["infer_ms"]
        round_trip_ms = (time.perf_counter() - w0) * 1000.0
    assert 50.0 <= infer_ms <= round_trip_ms  # the step's own 50 ms, within what the client waited


def _nd(a):
    return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}


def _hook(obj):
    if b"__ndarray__" in obj:
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
    return obj


def test_a_client_built_from_msgpack_and_websockets_only(scripted_server):
    with websockets.sync.client.connect(scripted_server.url, compression=None) as ws:
        meta = msgpack.unpackb(ws.recv(), object_hook=_hook)
        assert meta["server"] == "bridge-policy"
        obs = {k: (_nd(v) if isinstance(v, np.ndarray) else v) for k, v in frame(3).items()}
        ws.send(msgpack.packb(obs, use_bin_type=True))
        reply = msgpack.unpackb(ws.recv(), object_hook=_hook)
    assert reply["actions"].shape == (24, 7)
    assert np.allclose(reply["actions"][0, :3], frame(3)["robot0_eef_pos"])
    assert reply["expert"] in ("base", "support")


def test_remote_step_equals_local_step(scripted_server):
    local = ScriptedPolicy()
    window = {"robot0_eef_pos": np.array([[0.4, 0, 0.3]] * 3, np.float32),
              "robot0_eef_rot_axis_angle": np.array([[np.pi, 0, 0]] * 3, np.float32),
              "robot0_gripper_width": np.full((3, 1), 0.08, np.float32),
              START_POSE: np.array([0.4, 0, 0.3, np.pi, 0, 0], np.float32)}
    with PolicyClient(scripted_server.url, port=None) as c:
        remote = RemotePolicy(c).step(window, 1.5)
    mine = local.step(window, 1.5)
    assert np.allclose(remote.actions, mine.actions, atol=1e-6)
    assert np.allclose(remote.timestamps, mine.timestamps)
    assert remote.expert == mine.expert and remote.gains.stiffness == mine.gains.stiffness


def test_healthz(scripted_server):
    with urllib.request.urlopen(f"http://127.0.0.1:{scripted_server.port}/healthz", timeout=5) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_malformed_requests_get_errors_and_the_connection_keeps_serving(scripted_server):
    with PolicyClient(scripted_server.url, port=None) as c:
        ws = c._ws
        short_data = {b"__ndarray__": True, b"data": b"\0" * 5, b"dtype": "<f4", b"shape": [3]}
        object_dtype = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
        for bad in (b"\xc1\xc1 not msgpack", msgpack.packb([1, 2, 3]),
                    msgpack.packb({"robot0_eef_pos": short_data}), msgpack.packb({"robot0_eef_pos": object_dtype})):
            ws.send(bad)
            reply = ws.recv()
            assert isinstance(reply, str) and reply.startswith("error:")
        ws.send("a text frame")
        assert "text" in ws.recv()
        f = frame(0)
        del f["robot0_gripper_width"]
        with pytest.raises(ServerError, match="robot0_gripper_width"):
            c.infer(f)
        f = frame(0)
        f["robot0_eef_pos"] = np.array([np.nan, 0, 0], np.float32)
        with pytest.raises(ServerError, match="NaN"):
            c.infer(f)
        assert c.infer(frame(1))["actions"].shape == (24, 7)  # still serving


class CrashingPolicy(ScriptedPolicy):
    def step(self, window, t):
        if t > 0.05:
            raise RuntimeError("CUDA out of memory (pretend)")
        return super().step(window, t)


def test_a_failing_policy_step_is_reported_and_the_server_survives():
    with PolicyServer(CrashingPolicy(), ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url, port=None) as c:
            assert c.infer(frame(0))["actions"].shape == (24, 7)
            with pytest.raises(ServerError, match="policy step failed: RuntimeError: CUDA out of memory"):
                c.infer(frame(3))
            c.reset()
            assert c.infer(frame(0))["actions"].shape == (24, 7)  # same connection, still served


def test_oversized_requests(tmp_path):
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0, max_message_bytes=64 * 1024)) as srv:
        big = frame(0)
        big["camera0_rgb"] = np.zeros((160, 160, 3), np.uint8)  # 77 kB > 64 kB
        with PolicyClient(srv.url, port=None) as c:
            with pytest.raises(ServerError, match="exceeds the limit"):
                c.infer(big)
            assert c.infer(frame(1))["actions"].shape == (24, 7)
        huge = frame(0)
        huge["camera0_rgb"] = np.zeros((320, 320, 3), np.uint8)  # 307 kB > 4x the limit
        other = PolicyClient(srv.url, port=None)
        with PolicyClient(srv.url, port=None) as c:
            c._ws.send(__import__("bridge.runtime.protocol", fromlist=["packb"]).packb(huge))
            with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
                c._ws.recv()
            assert e.value.rcvd.code == 1009
        assert other.infer(frame(2))["actions"].shape == (24, 7)  # others unaffected
        other.close()


def test_token_is_required_and_checked():
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0, token=TOKEN)) as srv:
        with pytest.raises(BridgeError, match="401"):
            PolicyClient(srv.url, port=None)
        with pytest.raises(BridgeError, match="401"):
            PolicyClient(srv.url, port=None, token="wrong-token!")
        with pytest.raises(websockets.exceptions.InvalidStatus, match="401"):
            WebsocketClientPolicy("127.0.0.1", srv.port)  # openpi-client without api_key
        ok = WebsocketClientPolicy("127.0.0.1", srv.port, api_key=TOKEN)
        assert ok.infer(frame(0))["actions"].shape == (24, 7)
        with PolicyClient(srv.url, port=None, token=TOKEN) as c:
            assert c.infer(frame(0))["expert"] == "base"
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as r:
            assert r.status == 200


def test_bind_rule():
    for host in ("127.0.0.1", "127.0.0.5", "localhost", "::1", "[::1]"):
        assert is_loopback(host)
        check_bind(host, None)
    for host in ("0.0.0.0", "192.168.1.10", "::", "robot-pc.lab"):
        assert not is_loopback(host)
        with pytest.raises(ConfigError, match="token"):
            check_bind(host, None)
        check_bind(host, TOKEN)
    with pytest.raises(ConfigError, match="8 characters"):
        check_bind("0.0.0.0", "short")
    with pytest.raises(ConfigError):
        ServerConfig(host="0.0.0.0")


def test_two_concurrent_clients_have_independent_state(echo_server):
    results, errors = {}, []

    def drive(name, x0):
        try:
            with PolicyClient(echo_server.url, port=None) as c:
                out = [c.infer(frame(k, x0=x0)) for k in range(12)]
                c.reset()
                after = c.infer(frame(100, x0=x0))
                results[name] = (out, after)
        except Exception as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=drive, args=("a", 0.4)), threading.Thread(target=drive, args=("b", 0.7))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    for name, x0 in (("a", 0.4), ("b", 0.7)):
        out, after = results[name]
        assert [int(o["gate"][0]) for o in out] == list(range(1, 13))  # own call counter
        last = out[-1]["actions"][:, 0]
        assert np.allclose(last, x0 + 0.001 * np.array([5, 8, 11]), atol=1e-6)  # own history only
        assert int(after["gate"][0]) == 1  # reset cleared the counter ...
        assert np.allclose(after["actions"][:, 0], x0 + 0.1, atol=1e-6)  # ... and the history


def test_reset_message_openpi_style(echo_server):
    c = WebsocketClientPolicy("127.0.0.1", echo_server.port)
    c.infer(frame(0))
    c.infer(frame(1))
    assert c.infer({"__ctrl__": "reset"})["reset"] is True
    assert int(c.infer(frame(2))["gate"][0]) == 1


def test_decide_by_travels_in_the_reply_map_and_is_absent_otherwise():
    from bridge.runtime.protocol import output_to_reply, packb, reply_to_output, unpackb

    out = PolicyOutput(np.zeros((4, 7)), np.arange(4) * 0.1, "base", np.full(4, 0.9, np.float32),
                       np.ones(4, bool), profile("teleop"), decide_by=1.25)
    back = reply_to_output(unpackb(packb(output_to_reply(out))))
    assert back.decide_by == pytest.approx(1.25) and back.expert == "base"
    out.decide_by = None
    reply = output_to_reply(out)
    assert "decide_by" not in reply and reply_to_output(unpackb(packb(reply))).decide_by is None
