"""`bridge demo`'s closing note says what its numbers mean at its size."""

from bridge.eval.demo import size_note


def test_size_note_names_methods_whose_every_attempt_faulted():
    res = {"base_handheld": {"trials": 0, "faults": 9}, "bridge": {"trials": 3, "faults": 2},
           "base_teleop": {"trials": 0, "faults": 0}}
    note = size_note(res)
    assert note.startswith("Every attempt of Base Policy (Handheld) faulted")
    assert "BRIDGE" not in note.splitlines()[0] and "Teleoperated" not in note  # some valid trials / no attempts
    assert "results/cpu_long" in note
    assert size_note({"bridge": {"trials": 3, "faults": 0}}).startswith("At this size")
