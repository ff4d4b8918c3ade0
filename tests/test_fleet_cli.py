"""The `fleet` command line: every subcommand's --help has a description and real examples,
an option error names the option (a busy --base-port block: the port and the way out), an
unconverged lab run says so in words."""

from __future__ import annotations

import argparse
import shlex
import socket
from pathlib import Path

import pytest

from fleet.cli import build_parser, main
from tests.shim_support import free_udp_base_port

ROOT = Path(__file__).resolve().parent.parent
SMALL5 = ROOT / "configs" / "small5.yaml"
COMMANDS = ("check", "lab", "run", "report")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def example_lines(help_text: str, prog: str) -> list[list[str]]:
    """The example command lines of a --help text (continuations joined, comments and
    ``&& next command`` dropped) as argv lists without the program name."""
    text = help_text.split("examples:", 1)[1].replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        cmd = line.strip()
        if not cmd.startswith(prog + " "):
            continue
        argv = shlex.split(cmd, comments=True)
        if "&&" in argv:
            argv = argv[: argv.index("&&")]
        out.append(argv[1:])
    return out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_help_has_a_description_and_real_examples(command: str) -> None:
    sub = _subparsers(build_parser())[command]
    text = sub.format_help()
    assert sub.description and len(sub.description) > 60, command
    assert "\nexamples:\n" in text
    examples = example_lines(text, "fleet")
    mine = [argv for argv in examples if argv[0] == command]
    assert 2 <= len(mine) <= 4, examples
    for argv in examples:
        build_parser().parse_args(argv)  # every example is a valid command line
        if argv[0] != "report":
            assert (ROOT / argv[1]).exists(), argv  # and names a real scenario file


def test_top_level_help_lists_examples() -> None:
    assert example_lines(build_parser().format_help(), "fleet")


def test_companion_help_examples_are_real_command_lines() -> None:
    from companion.cli import build_parser as companion_parser

    examples = example_lines(companion_parser().format_help(), "companion")
    assert 2 <= len(examples) <= 6
    for argv in examples:
        args = companion_parser().parse_args(argv)
        assert Path(ROOT / args.scenario).exists(), argv


def test_busy_base_port_block_names_the_port_and_the_way_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = free_udp_base_port(5)
    taken = base + 40 + 2  # the shim's port for vehicle 3
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", taken))
        rc = main(["run", str(SMALL5), "--base-port", str(base), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"fleet: error: --base-port: UDP port {taken} (127.0.0.1) is already in use" in err
    assert f"uses UDP {base}..{base + 4} (companions) and {base + 40}..{base + 44} (shim)" in err
    assert "Another sitl-shim or PX4 SITL" in err and f"--base-port {base + 100}" in err
    assert not (tmp_path / "o" / "logs").exists()  # refused before anything started


def test_unconverged_lab_run_says_did_not_converge(capsys: pytest.CaptureFixture[str]) -> None:
    # small5 reaches e_m < 0.01 after ~5 s: a 2 s flight does not
    argv = [
        "lab",
        str(SMALL5),
        "--quiet",
        "--set",
        "duration_s=2",
        "--set",
        "metric_window_s=[1,2]",
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "STA: did not converge (e_m < 0.01 not reached)" in out
    assert "at - s" not in out
    assert main(["lab", str(SMALL5), "--quiet"]) == 0
    assert "STA: converged (e_m < 0.01) at 5.3" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "why"),
    [
        (["--realtime", "--start-at", "5"], "only in lockstep"),
        (["--start-at", "-1"], "must be a sim time >= 0 s"),
        (["--start-at", "nan"], "must be a sim time >= 0 s"),
    ],
)
def test_start_at_is_a_lockstep_sim_time(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], why: str
) -> None:
    rc = main(["run", str(SMALL5), *args, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and f"--start-at: {why}" in err, err
    assert not (tmp_path / "o" / "logs").exists()  # refused before anything started
