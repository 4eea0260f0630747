"""`bridge report LOG.npz` plots a real runtime-loop log (scripted policy, kinematic arm)."""

import numpy as np

from bridge.cli import main


def test_report_plots_a_run_log(tmp_path):
    from bridge.runtime.backends import KinematicBackend
    from bridge.runtime.loop import LoopConfig, run_episode
    from bridge.runtime.scripted_policy import ScriptedPolicy

    start = np.array([0.40, 0.0, 0.25, np.pi, 0.0, 0.0])
    backend = KinematicBackend(start_pose=start)
    backend.reset()
    policy = ScriptedPolicy(goal=(0.45, 0.02, 0.2, np.pi, 0.0, 0.0), speed=0.05)
    log = tmp_path / "run.npz"
    summary = run_episode(policy, backend, LoopConfig(max_duration_s=2.0), log_path=log)
    assert summary.frames > 10
    assert main(["report", str(log), "--out", str(tmp_path / "fig")]) == 0
    png = tmp_path / "fig" / "run.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000


def test_report_rejects_a_non_log(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    assert main(["report", str(bad)]) == 2
    assert "not a rollout log" in capsys.readouterr().err
