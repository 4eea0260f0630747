"""The study registry: each study declared once, and what it declares is what the bench and report use."""

from bridge.eval import bench, report
from bridge.eval.presets import TASKS
from bridge.eval.studies import REGISTRY, STUDIES


def test_every_study_is_declared_with_names_the_report_and_the_bench_know():
    assert STUDIES == ("switching", "data_scaling", "cross_robot", "tokens", "support_coverage", "takeover", "gains",
                       "auto_labels")
    for study in REGISTRY.values():
        assert study.evaluates, study.name
        assert [m for m in study.evaluates if m not in report.METHOD_NAMES] == [], study.name
        assert set(study.tasks) <= set(TASKS) and study.help
    # a study's datasets get their own seed slots, beside the main four
    assert bench.DATASET_SEEDS == {"eval": 1, "base": 2, "support": 3, "full_teleop": 4, "base_extra": 5,
                                   "support_more": 6, "support_robotB": 7, "full_teleop_rgb": 4, "support_wide": 3,
                                   "support_takeover": 8}
    evaluated = [m for s in REGISTRY.values() for m in s.evaluates]
    assert len(evaluated) == len(set(evaluated)) and not set(evaluated) & set(bench.METHODS)


def test_a_study_on_a_task_it_does_not_run_on_is_skipped_with_a_message(tmp_path, capsys):
    from bridge.eval.bench import Bench, BenchOptions
    from bridge.eval.presets import get_preset
    from bridge.eval.studies import TaskRun

    b = Bench(BenchOptions(out=tmp_path, tasks=("pulley",), preset=get_preset("tiny"), studies=("cross_robot",)))
    assert b.studies(TaskRun("pulley", {}, {}, {}, ["C"], {"full": 1.0})) == {}
    assert "pulley: cross_robot study skipped (runs on pipe, battery)" in capsys.readouterr().err


def test_the_gains_study_runs_exactly_where_the_contact_phase_has_gains_of_its_own():
    from bridge.sim.tasks import TASKS as SIM_TASKS

    own = {t for t in TASKS if SIM_TASKS[t].spec.support_gains is not None}
    assert set(REGISTRY["gains"].tasks) == own == {"pipe", "battery"}
