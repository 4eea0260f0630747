import json
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from bridge.cli import main
from bridge.runtime.loop import load_log
from bridge.runtime.scripted_policy import ScriptedPolicy
from bridge.runtime.server import PolicyServer, ServerConfig


def test_run_kinematic_trials_write_logs(tmp_path, capsys):
    logdir = tmp_path / "logs"
    assert main(["run", "--sim", "kinematic", "--policy", "scripted", "--trials", "2", "--duration", "1",
                 "--log", str(logdir), "--json"]) == 0
    out = capsys.readouterr().out
    summaries = json.loads(out.strip().splitlines()[-1])
    assert len(summaries) == 2 and summaries[0]["policy_calls"] == 5
    for i in range(2):
        log = load_log(logdir / f"trial_{i:03d}.npz")
        assert log["observed_pose"].shape == (30, 6)
        assert log["meta"]["seed"] == i and log["meta"]["policy"] == "scripted"


def test_run_in_the_sim_through_a_running_server_with_a_token(tmp_path):
    pytest.importorskip("bridge.sim")
    token = "a-long-token"
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0, token=token)) as srv:
        log = tmp_path / "run.npz"
        assert main(["run", "--sim", "battery", "--server", srv.url, "--token", token, "--duration", "1",
                     "--log", str(log)]) == 0
        assert srv.connections == 1
    data = load_log(log)
    assert data["t"].shape == (30,) and np.all(np.isfinite(data["observed_pose"]))
    assert data["meta"]["summary"]["outcome"]["faulted"] is False


def test_run_without_the_token_fails_cleanly(capsys):
    with PolicyServer(ScriptedPolicy(), ServerConfig(port=0, token="a-long-token")) as srv:
        assert main(["run", "--sim", "kinematic", "--server", srv.url, "--duration", "1"]) == 2
    assert "401" in capsys.readouterr().err


def test_serve_refuses_a_public_address_without_a_token(capsys):
    assert main(["serve", "scripted", "--host", "0.0.0.0"]) == 2
    assert "token" in capsys.readouterr().err


def test_serve_missing_checkpoint(capsys):
    assert main(["serve", "/nonexistent/ckpt", "--port", "0"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bridge_serve_command_answers_healthz():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "serve", "scripted", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                    assert r.status == 200
                    break
            except OSError:
                if time.time() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.2)
        from bridge.runtime.client import PolicyClient

        with PolicyClient("127.0.0.1", port) as c:
            assert c.metadata["checkpoint"] == "scripted"
    finally:
        proc.terminate()
        proc.wait(timeout=10)
