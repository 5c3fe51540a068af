from __future__ import annotations

import subprocess
import sys

import pytest

from lorna_geo.cli.main import _command_modules, build_parser, main


def test_every_subcommand_has_help(capsys):
    names = [m.NAME for m in _command_modules()]
    assert "check" in names and "bench" in names
    for name in names:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        assert f"lorna-geo {name}" in capsys.readouterr().out


def test_unknown_subcommand_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["fly-to-the-moon"])
    assert e.value.code == 2


def test_user_error_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lorna_geo", "check", str(tmp_path / "missing")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == [f"lorna-geo check: error: {tmp_path / 'missing'}: dataset folder not found"]


def test_internal_error_exits_1(monkeypatch, capsys):
    from lorna_geo.cli.commands import check

    def broken(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(check, "run", broken)
    assert main(["check", "anything"]) == 1
    err = capsys.readouterr().err
    assert "internal error: RuntimeError: boom" in err and "Traceback" not in err
