"""Bad input through the command line: exit 2 and one line on stderr, never a traceback.

Every case runs ``usoctl.cli.main`` the way the ``usoctl`` command does and checks the exit
code (2: bad input; 1 is only for a run the supervisor stopped), that stderr is ONE line naming
the file or flag, the key and the value and what is allowed, and that no traceback escaped.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from scenes import write_short_constraint_set

from usoctl.cli import main
from usoctl.config import MAX_FILE_BYTES, load_toml
from usoctl.errors import ConfigError
from usoctl.plan import MAX_PLANE_OFFSET_MM, WORKSPACE_MM, load_plan

ENTRY = "entry_mm = [550.0, -50.0, 150.0]"
END = "end_mm = [550.0, -40.0, 150.0]"  # the short set's line: 10 mm along +y
NORMAL = "normal = [0.0, 0.0, 1.0]"
TARGET = "target_mm = 1.0"


def _main(argv: list[str]) -> int:
    """``main(argv)``; argparse's exit (``SystemExit``) as its code."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as e:
        assert isinstance(e.code, int)
        return e.code


def refused(capsys, argv: list, *parts: str) -> str:
    """Run ``argv``: exit 2, one line on stderr holding every one of ``parts``; the line."""
    code = _main(argv)
    captured = capsys.readouterr()
    err = captured.err
    assert "Traceback" not in err + captured.out
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for part in parts:
        assert part in err, (part, err)
    return lines[0]


@pytest.fixture
def short(tmp_path) -> Path:
    """A valid short constraint set."""
    path = tmp_path / "short.toml"
    write_short_constraint_set(path)
    return path


def edited(short: Path, name: str, old: str, new: str) -> Path:
    """A copy of the short set named ``name`` with ``old`` replaced by ``new``."""
    text = short.read_text()
    assert old in text, old
    path = short.with_name(name)
    path.write_text(text.replace(old, new, 1))
    return path


# --- 1. Files: every TOML reader goes through config.load_toml ------------------------------


def test_invalid_utf8_names_the_line(capsys, short):
    bad = short.with_name("latin1.toml")
    bad.write_bytes(short.read_bytes().replace(b"(paper task)", b"(caf\xe9)"))
    line = next(i for i, x in enumerate(short.read_text().splitlines(), 1) if "paper task" in x)
    refused(capsys, ["check", bad], "latin1.toml", "not UTF-8", r"b'\xe9'", f"line {line},")


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be"])
def test_utf16_is_refused(capsys, short, encoding):
    bad = short.with_name(f"{encoding}.toml")
    bad.write_bytes(short.read_text().encode(encoding))  # "utf-16": with a byte-order mark
    refused(capsys, ["check", bad], f"{encoding}.toml", "UTF-16", "expected a UTF-8 TOML")


@pytest.mark.parametrize(
    "data",
    [bytes(range(256)) * 8, bytes(range(128, 256)) * 8, b"\x89PNG\r\n\x1a\n" + bytes(500)],
    ids=["all_bytes", "high_bytes", "png"],
)
def test_binary_garbage_is_refused(capsys, tmp_path, data):
    bad = tmp_path / "garbage.toml"
    bad.write_bytes(data)
    line = refused(capsys, ["check", bad], "garbage.toml", "expected a UTF-8 TOML")
    assert "binary" in line or "not UTF-8" in line


def test_utf8_bom_is_accepted(capsys, short):
    with_bom = short.with_name("bom.toml")
    with_bom.write_bytes(b"\xef\xbb\xbf" + short.read_bytes())
    assert _main(["check", with_bom]) == 0
    assert "valid" in capsys.readouterr().out
    a, b = load_plan(with_bom).summary_dict(), load_plan(short).summary_dict()
    a.pop("source"), b.pop("source")
    assert a == b


def test_directory_is_refused(capsys, tmp_path):
    refused(capsys, ["check", tmp_path], str(tmp_path), "is a directory", "expected a UTF-8")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="no /proc")
def test_proc_files_are_refused(capsys):
    refused(capsys, ["check", "/proc/self/status"], "/proc/self/status", "not valid TOML")
    refused(capsys, ["run", "/proc/self/mem"], "/proc/self/mem", "cannot read the file")


def test_devices_and_pipes_are_not_opened(capsys, tmp_path):
    refused(capsys, ["check", os.devnull], os.devnull, "character device")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # opening it would block until a writer comes
    refused(capsys, ["check", fifo], "fifo.toml", "named pipe")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file_is_refused(capsys, short):
    short.chmod(0)
    try:
        refused(capsys, ["check", short], "short.toml", "cannot read the file", "ermission")
    finally:
        short.chmod(0o644)


def test_missing_file_is_refused(capsys, tmp_path):
    refused(capsys, ["run", tmp_path / "nope.toml"], "nope.toml", "file not found")


def test_huge_file_is_refused(capsys, short):
    big = short.with_name("big.toml")
    big.write_text(short.read_text() + "#" * MAX_FILE_BYTES + "\n")
    refused(capsys, ["check", big], "big.toml", f"larger than {MAX_FILE_BYTES} bytes")


def test_deep_nesting_and_huge_integer_literals_are_refused(capsys, tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    refused(capsys, ["check", deep], "deep.toml", "nested too deeply")
    digits = tmp_path / "digits.toml"
    digits.write_text("x = 1" + "0" * 5000 + "\n")
    refused(capsys, ["check", digits], "digits.toml", "not valid TOML", "digits")


def test_every_toml_reader_checks_its_file(capsys, short, tmp_path):
    utf16 = tmp_path / "cell16.toml"
    utf16.write_bytes("[robot]\n".encode("utf-16"))
    refused(capsys, ["check", short, "--cell", tmp_path], "is a directory")
    refused(capsys, ["check", short, "--cell", utf16], "cell16.toml", "UTF-16")
    refused(capsys, ["run", short, "--calibration", utf16], "cell16.toml", "UTF-16")
    line = ["--start", "550,-50,150", "--end", "550,50,150", "--normal", "0,0,1"]
    track = tmp_path / "t.csv"
    track.write_text("t,x,y,z\n0,550,-50,150\n0.1,550,-49,150\n")
    refused(capsys, ["analyze", track, "--constraints", utf16], "cell16.toml", "UTF-16")
    refused(
        capsys, ["analyze", track, *line, "--target-depth", "4", "--calibration", tmp_path], "dir"
    )
    refused(capsys, ["calibrate", "tip", track, "--calibration", utf16], "UTF-16")


def test_load_toml_raises_config_error_with_the_path(tmp_path):
    path = tmp_path / "x.toml"
    path.write_bytes(b"a = 1\n\xff\n")
    with pytest.raises(ConfigError) as info:
        load_toml(path)
    assert info.value.path == str(path) and "line 2" in str(info.value)


# --- 2. Numbers -------------------------------------------------------------------------------


def test_integer_too_large_for_a_float_names_the_key(capsys, short):
    bad = edited(short, "bigint.toml", TARGET, "target_mm = 1" + "0" * 400)
    refused(capsys, ["check", bad], "bigint.toml", "depth.target_mm", "401 digits", "too large")
    bad = edited(short, "bigvec.toml", ENTRY, f"entry_mm = [550, {-(10**400)}, 150]")
    refused(capsys, ["run", bad], "bigvec.toml", "line.entry_mm[1]", "too large")


def test_float_literal_too_large_reads_as_inf_and_is_refused(capsys, short):
    bad = edited(short, "inf.toml", ENTRY, "entry_mm = [1e400, -50.0, 150.0]")
    refused(capsys, ["check", bad], "inf.toml", "line.entry_mm", "inf", "finite")


@pytest.mark.filterwarnings("error::RuntimeWarning")  # no overflow in a norm
def test_huge_or_tiny_direction_and_normal_are_normalised(short):
    direction = edited(short, "dir.toml", END, "direction = [0, 1e200, 1e-3]\nlength_mm = 10.0")
    plan = load_plan(direction)
    np.testing.assert_allclose(plan.end, [0.55, -0.04, 0.15], atol=1e-12)
    normal = load_plan(edited(short, "n.toml", NORMAL, "normal = [1e200, 0, 1e200]")).normal
    np.testing.assert_allclose(normal, [2**-0.5, 0.0, 2**-0.5], atol=1e-15)
    tiny = load_plan(edited(short, "tiny.toml", NORMAL, "normal = [0, 0, 1e-300]")).normal
    np.testing.assert_array_equal(tiny, [0.0, 0.0, 1.0])
    subnormal = edited(short, "sub.toml", END, "direction = [0, 5e-324, 0]\nlength_mm = 10.0")
    np.testing.assert_allclose(load_plan(subnormal).end, [0.55, -0.04, 0.15], atol=1e-12)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("command", ["check", "run"])
def test_entry_far_outside_the_workspace_is_refused(capsys, short, command):
    bad = edited(short, "far.toml", ENTRY, "entry_mm = [1e300, 0, 0]")
    refused(capsys, [command, bad], "far.toml", "line.entry_mm", "1e+300", f"{WORKSPACE_MM:g} mm")


def test_workspace_bound_on_every_point(capsys, short):
    bad = edited(short, "end.toml", END, f"end_mm = [550.0, -40.0, {-WORKSPACE_MM - 1:.1f}]")
    refused(capsys, ["check", bad], "line.end_mm", f"z = {-WORKSPACE_MM - 1:g} mm", "workspace")
    near = f"entry_mm = [550.0, {WORKSPACE_MM - 5:.1f}, 150.0]"
    both = edited(short, "both.toml", ENTRY, near)
    both = edited(both, "len.toml", END, "direction = [0.0, 1.0, 0.0]\nlength_mm = 10.0")
    refused(capsys, ["check", both], "len.toml", "line.length_mm", "y = 5005 mm")


# --- 3. No silent projection: the line lies in the surface plane ------------------------------


def test_end_off_the_surface_plane_is_refused(capsys, tmp_path):
    # The case: 100 mm above the plane, 45 deg out of it; it used to be projected.
    path = tmp_path / "default.toml"
    from usoctl.resources import default_constraint_set

    path.write_text(
        default_constraint_set()
        .read_text()
        .replace("end_mm = [550.0, 50.0, 150.0]", "end_mm = [550, 50, 250]")
    )
    refused(
        capsys,
        ["check", path],
        "default.toml",
        "line.end_mm",
        "[550, 50, 250]",
        "100 mm above",
        f"at most {MAX_PLANE_OFFSET_MM:g} mm",
        "not projected",
    )


def test_end_within_the_plane_tolerance_is_accepted(capsys, short):
    ok = edited(short, "ok.toml", END, "end_mm = [550.0, -40.0, 150.05]")
    assert _main(["check", ok]) == 0
    capsys.readouterr()
    bad = edited(short, "bad.toml", END, "end_mm = [550.0, -40.0, 149.8]")
    refused(capsys, ["check", bad], "line.end_mm", "0.2 mm below", "at most 0.1 mm")


def test_direction_out_of_the_plane_names_the_angle(capsys, short):
    # 0.05 mm over 10 mm is allowed; 0.5 mm (2.86 deg) is not: the limit is 0.573 deg.
    ok = edited(short, "ok.toml", END, "direction = [0.0, 1.0, 0.005]\nlength_mm = 10.0")
    assert _main(["check", ok]) == 0
    capsys.readouterr()
    bad = edited(short, "bad.toml", END, "direction = [0.0, 1.0, 0.05]\nlength_mm = 10.0")
    refused(
        capsys,
        ["check", bad],
        "line.direction",
        "[0.0, 1.0, 0.05]",
        "2.86 deg",
        "at most 0.573 deg",
        "0.1 mm over the length",
    )


def test_normal_tilted_against_the_line_is_refused(capsys, short):
    bad = edited(short, "tilt.toml", NORMAL, "normal = [0.0, 0.1, 1.0]")  # end 1 mm off
    refused(capsys, ["check", bad], "line.end_mm", "0.995 mm above", "[0.0, 0.1, 1.0]")


def test_normal_parallel_to_the_line_has_its_own_message(capsys, short):
    bad = edited(short, "par.toml", NORMAL, "normal = [0.0, 1.0, 0.0]")
    refused(
        capsys, ["check", bad], "line.normal", "parallel to the line", "0.0 deg", "at most 0.1 mm"
    )


# --- 4. The run folder ------------------------------------------------------------------------


def test_log_naming_a_file_is_refused(capsys, short, tmp_path):
    file = tmp_path / "log.txt"
    file.write_text("keep me")
    refused(capsys, ["run", short, "--log", file, "--json"], "--log", "log.txt", "is a file")
    refused(capsys, ["run", short, "--log", file / "sub", "--json"], "--log", "cannot create")
    assert file.read_text() == "keep me"


def test_log_never_overwrites_a_run_log(capsys, short, tmp_path):
    folder = tmp_path / "log"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")  # a non-empty folder without a run log: used
    argv = ["run", short, "--log", folder, "--json", "--tick-ms", "5"]
    assert _main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["completed"] and (folder / "notes.txt").read_text() == "mine"
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    refused(capsys, argv, "--log", "already holds a run's log", "ticks.json", "overwritten")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


# --- 5. Other command-line arguments ----------------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "1e400"])
def test_bad_tick_ms(capsys, short, value):
    refused(capsys, ["check", short, "--tick-ms", value], "--tick-ms", "allowed: 0.1 to 20 ms")


@pytest.mark.parametrize(
    ("flag", "value"), [("--depth", "nan"), ("--speed", "inf"), ("--pass-depth", "-inf")]
)
def test_non_finite_overrides(capsys, short, flag, value):
    refused(capsys, ["check", short, f"{flag}={value}"], flag, value, "finite")


def test_argument_errors_are_one_line(capsys, short):
    refused(capsys, ["run", short, "--tick-ms", "abc"], "--tick-ms", "'abc'", "usoctl run --help")
    refused(capsys, ["check", short, "--robot", "fri", "--port", "70000"], "--port", "1 to 65535")
    refused(capsys, ["check", short, "--cpu", "-1"], "--cpu", "'-1'", "0 to 4095")
    refused(capsys, ["check", short, "--cpu", str(10**30)], "--cpu", "0 to 4095")
    refused(capsys, ["check", short, "--no-such-flag"], "unrecognized arguments")
    refused(capsys, ["calibrate"], "calibrate")


def test_plot_naming_a_file_is_refused_before_the_run(capsys, short, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    file = tmp_path / "plots"
    file.write_text("")
    log = tmp_path / "log"
    refused(capsys, ["run", short, "--plot", file, "--log", log, "--json"], "--plot", "is a file")
    assert not (log / "ticks.bin").exists()


def _track(tmp_path: Path) -> Path:
    path = tmp_path / "trial.csv"
    rows = "".join(f"{0.1 * i:.1f},550,{-50 + i},150\n" for i in range(30))
    path.write_text("t,x,y,z\n" + rows)
    return path


LINE = ["--start", "550,-50,150", "--end", "550,50,150", "--normal", "0,0,1"]


def test_analyze_bad_files_exit_2(capsys, tmp_path):
    depth = ["--target-depth", "4"]
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n0,1,2,oops\n")
    refused(capsys, ["analyze", bad, *LINE, *depth], "bad.csv, line 2", "'oops'")
    latin = tmp_path / "latin.csv"
    latin.write_bytes(b"t,x,y,z\n0,1,2,3\xe9\n")
    refused(capsys, ["analyze", latin, *LINE, *depth], "latin.csv", "not UTF-8", r"b'\xe9'")
    utf16 = tmp_path / "u16.csv"
    utf16.write_bytes("t,x,y,z\n0,1,2,3\n".encode("utf-16"))
    refused(capsys, ["analyze", utf16, *LINE, *depth], "u16.csv", "not UTF-8")
    refused(capsys, ["analyze", tmp_path, *LINE, *depth], str(tmp_path))
    refused(capsys, ["analyze", tmp_path / "none.csv", *LINE, *depth], "none.csv")


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_analyze_bad_arguments_exit_2(capsys, tmp_path):
    track = _track(tmp_path)
    depth = ["--target-depth", "4"]
    file = tmp_path / "afile"
    file.write_text("")
    refused(capsys, ["analyze", track, *LINE, *depth, "--plot", file], "--plot", "is a file")
    far = ["--start", "1e300,-50,150", *LINE[2:]]
    refused(capsys, ["analyze", track, *far, *depth], "--start", "5000 mm")
    big_normal = [*LINE[:4], "--normal", "0,0,1e300"]
    assert _main(["analyze", track, *big_normal, *depth, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["line_length_mm"] == 100.0


def test_calibrate_bad_outputs_and_noise(capsys, tmp_path, short):
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,z,qw,qx,qy,qz\n0,0,0,1,0,0,0\n")
    refused(capsys, ["calibrate", "pivot", poses, "--noise-mm", "nan"], "--noise-mm", "'nan'")
    refused(capsys, ["calibrate", "pivot", poses, "--out", tmp_path], "--out", "is a folder")
    refused(
        capsys,
        ["calibrate", "hand-eye", poses, "--out", tmp_path / "no" / "cal.toml"],
        "--out",
        "does not exist",
    )
    cal = tmp_path / "cal.toml"
    cal.write_text("[calibration]\n")
    argv = ["calibrate", "tip", poses, "--calibration", cal, "--tool-out", tmp_path]
    refused(capsys, argv, "--tool-out", "is a folder")
    argv = ["calibrate", "tip", poses, "--calibration", cal, "--tool", tmp_path, "--tool-out"]
    refused(capsys, [*argv, tmp_path / "t.toml"], str(tmp_path), "is a directory")


def test_register_checks_the_input_line(capsys, tmp_path, short):
    from usoctl.calibration.calibration_file import CellCalibration, save_cell_calibration

    cal = tmp_path / "cal.toml"
    save_cell_calibration(CellCalibration(np.eye(4), None, None), cal)
    points = tmp_path / "points.csv"
    points.write_text("label,x,y,z\nentry,550,-50,150\n")
    bad = edited(short, "bad.toml", NORMAL, 'normal = "up"')
    argv = ["register", points, "--calibration", cal, "--constraints", bad]
    refused(capsys, [*argv, "--out", tmp_path / "o.toml"], "bad.toml", "line.normal", "'up'")
    refused(capsys, [*argv, "--out", tmp_path], "--out", "is a folder")


def test_main_reports_any_usoctl_error_on_one_line(capsys, short, monkeypatch):
    from usoctl.cli import check
    from usoctl.errors import DataError

    def broken(args):
        raise DataError("first line\n  second line")

    monkeypatch.setattr(check, "load_setup", broken)
    line = refused(capsys, ["check", short], "first line | second line")
    assert line.startswith("usoctl check: error: ")


@pytest.mark.skipif(sys.platform != "linux", reason="Linux /proc")
def test_proc_as_cell_file(capsys, short):
    refused(capsys, ["check", short, "--cell", "/proc/self/status"], "not valid TOML")
