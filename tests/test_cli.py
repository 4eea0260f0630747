import subprocess
import sys

from bridge.cli import build_parser, main


def test_help_lists_every_command():
    text = build_parser().format_help()
    for cmd in ("data", "sim", "train", "serve", "run", "record", "eval", "report", "bench", "demo"):
        assert cmd in text, f"`bridge {cmd}` missing from --help"


def test_console_entry_point_runs():
    for module in ("bridge.cli", "bridge"):  # `python -m bridge` too, for a checkout on PYTHONPATH
        out = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True)
        assert out.returncode == 0 and "bridge-policy" in out.stdout, module


def test_user_error_is_one_line_and_exit_2(tmp_path, capsys):
    code = main(["data", "validate", str(tmp_path / "does-not-exist.zarr")])
    captured = capsys.readouterr()
    lines = (captured.out + captured.err).strip().splitlines()
    assert code == 2
    assert any("does-not-exist.zarr" in line and "no such file" in line for line in lines)


def test_eval_rejects_a_non_positive_period_before_loading_anything(tmp_path, capsys):
    code = main(["eval", str(tmp_path / "no-ckpt"), "--task", "battery", "--replan-period", "0"])
    lines = [x for x in (capsys.readouterr().err).strip().splitlines() if x]
    assert code == 2
    assert any("--replan-period must be positive, got 0.0" in line for line in lines)
