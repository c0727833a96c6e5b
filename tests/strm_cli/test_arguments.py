"""Numbers the CLI takes are checked where it reads them: a stream interval that is NaN, infinite, zero
or negative is refused by argparse, naming the flag, before any work starts."""

from __future__ import annotations

import pytest

from strm_cli.main import build_parser

COMMANDS = {
    "evaluate": ["evaluate", "runs/t0", "drive", "--region", "region", "--out", "report"],
    "tune": ["tune", "data.h5", "--val-drives", "drive", "--out", "tune"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "0", "-1", "soon"])
def test_a_stream_interval_that_is_not_a_positive_finite_number_is_refused(command, bad, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*COMMANDS[command], f"--stream-interval={bad}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--stream-interval" in err and repr(bad) in err, err


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_stream_interval_reaches_the_command_as_seconds(command):
    args = build_parser().parse_args([*COMMANDS[command], "--stream-interval", "2.5"])
    assert getattr(args, "stream_interval", getattr(args, "stream_interval_s", None)) == 2.5
    default = build_parser().parse_args(COMMANDS[command])
    assert getattr(default, "stream_interval", getattr(default, "stream_interval_s", None)) == 1.0


@pytest.mark.parametrize("flag, bad", [("--drives", "2"), ("--drives", "many"), ("--duration-s", "nan"),
                                       ("--duration-s", "0"), ("--duration-s", "-inf")])
def test_the_demos_drives_and_durations_are_checked_where_they_are_read(flag, bad, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["demo", f"{flag}={bad}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and repr(bad) in err, err
    args = build_parser().parse_args(["demo", "--drives", "3", "--duration-s", "60"])
    assert (args.drives, args.duration_s) == (3, 60.0)
