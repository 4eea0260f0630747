"""The evaluation engine: batched envs and worker processes give the sequential loop's trials;
faulted attempts are re-run up to the cap and the last one gives up; resume re-runs nothing done."""

import numpy as np
import pytest

from bridge.eval.success_stats import TrialResult
from bridge.eval.trials import evaluate, trial_seed
from bridge.runtime import backends
from bridge.runtime.loop import load_log
from bridge.runtime.scripted_policy import ScriptedPolicy

pytest.importorskip("mujoco")

TASK = "battery"
SHORT = dict(trials_per_position=2, max_episode_s=1.2, replan_period_s=0.2)
FIELDS = ("position", "trial", "attempt", "seed", "label", "success", "faulted", "gave_up", "steps", "sim_time_s")


class Reach(ScriptedPolicy):
    """Deterministic; 4 cm below and beside the start pose, so the arm moves and the trials' resets matter."""

    def step(self, window, t):
        self.goal = np.asarray(window["robot0_demo_start_pose"], dtype=np.float64) + [0.02, 0.01, -0.04, 0, 0, 0]
        return super().step(window, t)


def policy() -> ScriptedPolicy:
    return Reach(speed=0.08)


def outcomes(trials: list[TrialResult]) -> list[tuple]:
    return [tuple(getattr(t, f) for f in FIELDS) for t in trials]


@pytest.fixture
def faults_on(monkeypatch):
    """Make the sim report a fault for the attempts whose reset seed is in the returned set."""
    seeds: set[int] = set()
    reset, outcome = backends.SimBackend.reset, backends.SimBackend.outcome

    def reset_and_remember(self, seed=None, options=None):
        self._seed_for_test = seed
        return reset(self, seed, options)

    def maybe_faulted(self):
        out = outcome(self)
        if self._seed_for_test in seeds or "all" in seeds:
            out.update(faulted=True, fault_reason="injected by the test")
        return out

    monkeypatch.setattr(backends.SimBackend, "reset", reset_and_remember)
    monkeypatch.setattr(backends.SimBackend, "outcome", maybe_faulted)
    return seeds


def test_batched_envs_give_the_sequential_trials_and_trajectories(tmp_path, faults_on):
    faults_on.add(trial_seed(0, 1, 0, 0))  # C0's first attempt faults: its re-run is part of the comparison
    seq = evaluate(policy(), TASK, **SHORT, envs=1, workers=1, log_dir=tmp_path / "seq")
    bat = evaluate(policy(), TASK, **SHORT, envs=3, workers=1, log_dir=tmp_path / "bat")
    assert len(seq) == 7 and [(t.position, t.trial, t.attempt) for t in seq if t.faulted] == [("C", 0, 0)]
    assert outcomes(bat) == outcomes(seq)
    moved = 0.0
    for t in seq:  # every env followed, frame by frame, the trajectory it follows alone
        name = f"{TASK}__{t.position}{t.trial}_a{t.attempt}.npz"
        a, b = load_log(tmp_path / "seq" / name), load_log(tmp_path / "bat" / name)
        assert len(a["t"]) == len(b["t"]) == 36
        np.testing.assert_allclose(b["observed_pose"], a["observed_pose"], atol=1e-5)
        np.testing.assert_allclose(b["desired_pose"], a["desired_pose"], atol=1e-5)
        np.testing.assert_array_equal(b["expert"], a["expert"])
        moved = max(moved, float(np.linalg.norm(a["observed_pose"][-1, :3] - a["observed_pose"][0, :3])))
    assert moved > 0.01  # the arm moved: the comparison is about real trajectories
    starts = {tuple(np.round(load_log(tmp_path / "seq" / f"{TASK}__{p}0_a0.npz")["observed_pose"][0], 5))
              for p in "LR"}
    assert len(starts) == 2  # trials start differently (their own reset seeds)


def test_two_workers_give_the_sequential_trials():
    seq = evaluate(policy(), TASK, **SHORT, envs=1, workers=1)
    calls = []
    par = evaluate(policy(), TASK, **SHORT, envs=2, workers=2, on_trial=lambda so_far: calls.append(len(so_far)))
    assert outcomes(par) == outcomes(seq)
    assert calls == list(range(1, len(seq) + 1))  # on_trial in this process, once per arriving attempt


@pytest.mark.parametrize("envs", [1, 2])
def test_an_always_faulting_trial_gives_up_after_exactly_the_cap(faults_on, envs):
    faults_on.add("all")
    res = evaluate(policy(), TASK, trials_per_position=1, positions=["R"], max_retries=3, max_episode_s=0.3,
                   envs=envs, workers=1)
    assert [t.attempt for t in res] == [0, 1, 2, 3]  # the first attempt and 3 re-runs
    assert [t.seed for t in res] == [trial_seed(0, 0, 0, a) for a in range(4)]
    assert all(t.faulted and not t.success and t.label == "" for t in res)
    assert [t.gave_up for t in res] == [False, False, False, True]


def test_resume_reruns_nothing_done_and_continues_a_faulted_trial(faults_on):
    full = evaluate(policy(), TASK, **SHORT, envs=1, workers=1)
    done = [t for t in full if t.position == "L"]
    # C1 was interrupted after a faulted first attempt: the resumed run goes on with its re-run
    done.append(TrialResult(task=TASK, method="", position="C", trial=1, seed=trial_seed(0, 1, 1, 0), label="",
                            score=0.0, success=False, faulted=True, fault_reason="earlier run", attempt=0))
    arrivals = []
    res = evaluate(policy(), TASK, **SHORT, envs=3, workers=1, done=done,
                   on_trial=lambda so_far: arrivals.append(so_far[-1]))
    assert res[:len(done)] == done
    new = [(t.position, t.trial, t.attempt) for t in arrivals]
    assert sorted(new) == [("C", 0, 0), ("C", 1, 1), ("R", 0, 0), ("R", 1, 0)]
    c1 = [t for t in res if (t.position, t.trial) == ("C", 1)]
    assert [t.attempt for t in c1] == [0, 1] and not c1[1].faulted
    assert outcomes([t for t in res if t.position != "L" and (t.position, t.trial) != ("C", 1)]) == \
        outcomes([t for t in full if t.position != "L" and (t.position, t.trial) != ("C", 1)])


@pytest.mark.parametrize(("flag", "value"), [("--envs", "0"), ("--workers", "-1")])
def test_bridge_eval_rejects_a_non_positive_engine_size_before_loading_anything(tmp_path, capsys, flag, value):
    from bridge.cli import main

    code = main(["eval", str(tmp_path / "no-ckpt"), "--task", "battery", flag, value])
    assert code == 2
    assert f"{flag} must be positive, got {value}" in capsys.readouterr().err


class FailsOnSomeTrials(Reach):
    """Raises a BridgeError (as a server's error reply) on the trials seeded in ``bad_seeds``."""

    bad_seeds: frozenset = frozenset()

    def reset(self, seed=None):
        super().reset(seed)
        self.seed = seed

    def step(self, window, t):
        from bridge.errors import BridgeError

        if self.seed in self.bad_seeds:
            raise BridgeError("no chunk for this window")
        return super().step(window, t)


def test_a_policy_error_in_a_batch_reaches_only_its_own_env():
    bad = FailsOnSomeTrials(speed=0.08)
    bad.bad_seeds = frozenset({trial_seed(0, 0, 1), trial_seed(0, 2, 0)})  # L1 and R0
    seq = evaluate(bad, TASK, **SHORT, envs=1, workers=1)
    bat = evaluate(bad, TASK, **SHORT, envs=3, workers=1)
    assert outcomes(bat) == outcomes(seq)
    errors = [{f"{t.position}{t.trial}": t.extra["safety"].get("policy_error", 0) for t in res} for res in (seq, bat)]
    assert errors[1] == errors[0]
    assert {k for k, n in errors[1].items() if n} == {"L1", "R0"} and min(errors[1]["L1"], errors[1]["R0"]) >= 5
