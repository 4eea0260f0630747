"""`bridge demo`'s closing note says what its numbers mean at its size."""

from bridge.eval.demo import comparison_line, experts_lines, size_note


def test_size_note_names_methods_whose_every_attempt_faulted():
    res = {"base_handheld": {"trials": 0, "faults": 9}, "bridge": {"trials": 3, "faults": 2},
           "base_teleop": {"trials": 0, "faults": 0}}
    note = size_note(res)
    assert note.startswith("Every attempt of Base Policy (Handheld) faulted")
    assert "BRIDGE" not in note.splitlines()[0] and "Teleoperated" not in note  # some valid trials / no attempts
    assert "results/cpu" in note
    assert size_note({"bridge": {"trials": 3, "faults": 0}}).startswith("At this size")
    # given-up trials are in the denominator now: all three given up is still "every attempt faulted"
    assert size_note({"bridge": {"trials": 3, "gave_up": 3, "faults": 6}}).startswith("Every attempt of BRIDGE")
    assert size_note({"bridge": {"trials": 3, "gave_up": 2, "faults": 6}}).startswith("At this size")


def test_experts_lines_put_each_expert_beside_its_demonstrator():
    res = {"experts": {"support_alone": {"measure": "success from the support start (pre_insert)", "trials": 12,
                                         "successes": 11, "rate": 11 / 12, "ci95": [0.646, 0.989],
                                         "demonstrator_rate": 1.0, "ratio": 11 / 12}}}
    assert experts_lines(res) == ("Each expert against its demonstrator:\n  Support expert alone, success from the "
                                  "support start (pre_insert): 11/12 (92 %, 95 % CI 65-99 %), 0.92 of its "
                                  "demonstrator's 100 %")
    assert experts_lines({}) == ""


def test_comparison_line_says_what_the_paired_test_allows():
    def method(k, n, lo, hi):
        return {"successes": k, "trials": n, "success_rate": k / n, "ci95": [lo, hi]}

    res = {"bridge": method(28, 90, 0.225, 0.413), "base_handheld": method(8, 90, 0.046, 0.166),
           "comparisons": {"bridge_vs_base_handheld": {"diff": 0.222, "p_value": 8.8e-05}}}
    line = comparison_line(res)
    assert line.startswith("BRIDGE 28/90 (31 %, 95 % CI 22-41 %) against the handheld base 8/90 (9 %, 95 % CI 5-17 %)")
    assert "p = 8.8e-05" in line and "BRIDGE is ahead on the same trials" in line and "\n" not in line
    res["comparisons"]["bridge_vs_base_handheld"] = {"diff": 0.1, "p_value": 0.5}
    assert "not distinguishable at this size" in comparison_line(res)
    res["comparisons"]["bridge_vs_base_handheld"] = {"diff": -0.3, "p_value": 0.01}
    assert "the handheld base is ahead" in comparison_line(res)
    assert comparison_line({"bridge": res["bridge"]}) == ""


def test_the_demo_runs_end_to_end_with_two_jobs_and_states_its_size(tmp_path, monkeypatch, capsys):
    """`bridge demo` at the tiny preset's size: both processes, the results table, the sizes it used."""
    from dataclasses import replace

    from bridge.eval import presets
    from bridge.eval.demo import run_demo

    monkeypatch.setitem(presets.PRESETS, "demo", replace(presets.PRESETS["tiny"], name="demo"))
    assert run_demo(out=str(tmp_path / "demo"), jobs=2) == 0
    out = capsys.readouterr()
    assert "jobs: 2" in out.out
    assert "baselines in a second process" in out.err  # the bench's own stage line: jobs reached it
    for method in ("Base Policy (Handheld)", "Naive Mix", "BRIDGE", "Base Policy (Teleoperated)"):
        assert method in out.out
    assert "Sizes used: 3 base, 3 support" in out.out and "1 trials x 3 positions" in out.out
    line = next(x for x in out.out.splitlines() if x.startswith("BRIDGE ") and "against the handheld base" in x)
    assert "/3 (" in line and "exact McNemar p = " in line  # the one-line verdict, with intervals
    ledger = (tmp_path / "demo" / "ledger.json").read_text()
    assert '"battery/eval/base_teleop"' in ledger and (tmp_path / "demo" / "report.md").exists()
