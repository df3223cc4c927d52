"""Fuzz tests of the command line: random strings for numeric options, negative vectors.

Every subcommand gets random text, odd numerals (nan, inf, 1e400, huge, negative, empty) and
numbers for its numeric options: it accepts them or exits 2 with ONE line on stderr naming
the flag, never a traceback (:func:`fuzzing.cli`). ``run`` and ``check`` stop where the cut
would be built (:func:`fuzzing.stop_after_checks`): every value is checked before it.
Negative values are typed as they are (``--normal -0.05,0,1``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzzing import NUMBERS, ODD_CELLS, TEXT, cli, fuzz_settings, stop_after_checks
from hypothesis import example, given
from hypothesis import strategies as st

from usoctl.cli.common import OneLineParser, is_negative_numbers, join_negative_values

#: Words a numeric option meets: random text, odd numerals, numbers (also negative).
WORDS = st.one_of(
    TEXT,
    ODD_CELLS.filter(lambda s: len(s) < 100),
    NUMBERS.filter(lambda v: not isinstance(v, str)).map(repr),
    st.sampled_from(["-1", "0", "-0", "1e-3", "-1e-3", "5", "1_0", "0x10", " 5", "-", "--", "--x"]),
)
#: Comma-separated lists of words (vectors), mostly of three.
VECTORS = st.lists(st.one_of(WORDS, st.integers(-6000, 6000).map(str)), min_size=0, max_size=4).map(
    ",".join
)


@st.composite
def options(draw, names: list[str], values=WORDS, max_size: int = 3) -> list[str]:
    """One to ``max_size`` of ``names`` with random values (as two words or ``--flag=value``)."""
    out: list[str] = []
    for name in draw(st.lists(st.sampled_from(names), min_size=1, max_size=max_size)):
        value = draw(values)
        out += [f"{name}={value}"] if draw(st.booleans()) else [name, value]
    return out


def _track(path, x_mm: float = 550.0) -> None:
    rows = [f"{0.1 * k:.2f},{x_mm},{-50.0 + 9.0 * k:.2f},148.0" for k in range(12)]
    path.write_text("t,x,y,z\n" + "\n".join(rows) + "\n")


CUT_OPTIONS = ["--depth", "--speed", "--pass-depth", "--tick-ms", "--rt-priority", "--cpu"]
CUT_OPTIONS += ["--port"]


@fuzz_settings(50)
@given(command=st.sampled_from(["run", "check"]), argv=options(CUT_OPTIONS))
def test_run_and_check_numeric_options(capsys, command, argv):
    with stop_after_checks("usoctl.runtime.cut:build_cut"):
        code, _, err = cli(capsys, [command, *argv])
    assert code in (2, "accepted"), err


ANALYZE_OPTIONS = ["--target-depth", "--bin-mm", "--frame-rate", "--tolerance-mm"]
LINE = {"--start": "550,-50,150", "--end": "550,50,150", "--normal": "0,0,1"}


@fuzz_settings(50)
@given(
    vectors=options(list(LINE), VECTORS, max_size=2),
    numbers=st.one_of(st.just([]), options(ANALYZE_OPTIONS, max_size=2)),
)
def test_analyze_numeric_and_vector_options(tmp_path, capsys, vectors, numbers):
    _track(tmp_path / "track.csv")
    given_line = [a.split("=")[0] for a in vectors]
    line = [w for k, v in LINE.items() if k not in given_line for w in (k, v)]
    argv = ["analyze", tmp_path / "track.csv", *line, *vectors, "--target-depth", "4", *numbers]
    code, _, err = cli(capsys, [*argv, "--json"])
    assert code in (0, 2), err


NOISE_OPTIONS = {
    "hand-eye": [f"--{who}-noise-{unit}" for who in ("tracker", "robot") for unit in ("mm", "deg")],
    "pivot": ["--noise-mm", "--noise-deg"],
}


def _pivot_record(path) -> None:
    from usoctl.calibration import io, pivot

    d = pivot.simulate_pivot(12, np.random.default_rng(2), noise_trans_mm=0.07)
    T = d["marker_in_tracker"]
    q = np.array([io.rot_to_quat(R) for R in T[:, :3, :3]])
    rows = [",".join(f"{v:.9f}" for v in row) for row in np.hstack([T[:, :3, 3], q])]
    path.write_text("x,y,z,qw,qx,qy,qz\n" + "\n".join(rows) + "\n")


def _hand_eye_record(path) -> None:
    from usoctl.calibration import handeye, io

    d = handeye.simulate_hand_eye(10, np.random.default_rng(3), noise_trans_mm=0.05)
    cols = []
    for T in (d["flange_in_base"], d["marker_in_tracker"]):
        q = np.array([io.rot_to_quat(R) for R in T[:, :3, :3]])
        cols.append(np.hstack([T[:, :3, 3], q]))
    pose = ("x", "y", "z", "qw", "qx", "qy", "qz")
    header = [f"ee_{c}" for c in pose] + [f"tool_{c}" for c in pose]
    rows = [",".join(f"{v:.9f}" for v in row) for row in np.hstack(cols)]
    path.write_text(",".join(header) + "\n" + "\n".join(rows) + "\n")


@fuzz_settings(30)
@given(data=st.data(), command=st.sampled_from(list(NOISE_OPTIONS)))
def test_calibrate_numeric_options(tmp_path, capsys, data, command):
    record = tmp_path / f"{command}.csv"
    if not record.exists():
        (_hand_eye_record if command == "hand-eye" else _pivot_record)(record)
    argv = data.draw(options(NOISE_OPTIONS[command], max_size=4), label="options")
    code, _, err = cli(capsys, ["calibrate", command, record, "--json", *argv])
    assert code in (0, 2), err


@fuzz_settings(20)
@given(log=WORDS, plot=st.one_of(st.none(), WORDS))
@example(log="--", plot="-" + "1" * 440)  # "--plot=<a 480-character path>" taken as the folder
def test_replay_arguments(tmp_path, capsys, log, plot):
    argv = ["replay", log, *([] if plot is None else [f"--plot={tmp_path / plot}"])]
    code, _, err = cli(capsys, argv)
    assert code == 2, err


#: File names a command line can carry (no zero byte: argv cannot hold one).
NAMES = st.one_of(WORDS, st.sampled_from([".", "/", "..", "~", "/proc/self/status", "a" * 300]))
NAMES = NAMES.filter(lambda s: "\x00" not in s)

FILE_COMMANDS = [
    lambda f, t: ["check", f],
    lambda f, t: ["check", "--cell", f],
    lambda f, t: ["run", "--calibration", f],
    lambda f, t: ["analyze", f, *LINE_ARGS],
    lambda f, t: ["analyze", t, "--calibration", f, *LINE_ARGS],
    lambda f, t: ["analyze", t, "--constraints", f],
    lambda f, t: ["replay", f],
    lambda f, t: ["calibrate", "pivot", f],
    lambda f, t: ["calibrate", "tip", t, "--calibration", f],
    lambda f, t: ["register", t, "--calibration", f, "--constraints", f, "--out", f"{f}.out"],
]
LINE_ARGS = [w for k, v in LINE.items() for w in (k, v)] + ["--target-depth", "4"]


@fuzz_settings(50)
@given(name=NAMES, command=st.sampled_from(FILE_COMMANDS))
def test_file_arguments(tmp_path, capsys, name, command):
    """Random names for every file argument: refused on one line (or read), run in an empty
    folder."""
    track = tmp_path / "track.csv"
    _track(track)
    with pytest.MonkeyPatch.context() as mp, stop_after_checks("usoctl.runtime.cut:build_cut"):
        mp.chdir(tmp_path / "cwd" if (tmp_path / "cwd").is_dir() else _mkdir(tmp_path / "cwd"))
        code, _, err = cli(capsys, command(name, track))
    assert code in (0, 2, "accepted"), err


def _mkdir(path):
    path.mkdir()
    return path


# -- negative values, as typed --------------------------------------------------------------


def test_negative_vectors_are_taken_as_typed(tmp_path, capsys):
    """``--start -550,...`` and ``--normal -0.05,0,1`` read as the values they are: the same
    result as the ``--flag=value`` form and as an abbreviated flag."""
    _track(tmp_path / "track.csv", x_mm=-550.0)
    line = ["--start", "-550,-50,150", "--end", "-550,50,150", "--target-depth", "4"]
    results = []
    for normal in (["--normal", "-0.05,0,1"], ["--normal=-0.05,0,1"], ["--norm", "-0.05,0,1"]):
        code, out, err = cli(capsys, ["analyze", tmp_path / "track.csv", *line, *normal, "--json"])
        assert code == 0, err
        results.append(json.loads(out))
    assert results[0] == results[1] == results[2]
    assert results[0]["line_length_mm"] == pytest.approx(100.0)
    assert results[0]["samples_in_bone"] > 0  # the track is 2 mm below the tilted surface


def test_negative_scalars_reach_the_range_check(capsys):
    code, _, err = cli(capsys, ["analyze", "x.csv", "--target-depth", "-1e-3"])
    assert code == 2 and "--target-depth" in err and "must be > 0" in err, err
    with stop_after_checks("usoctl.runtime.cut:build_cut"):
        code, _, err = cli(capsys, ["check", "--depth", "-2.5e0"])
    assert code == 2 and "--depth" in err and "-2.5" in err, err


@pytest.mark.parametrize(
    ("argv", "joined"),
    [
        (["--normal", "-0.05,0,1"], ["--normal=-0.05,0,1"]),
        (
            ["--start", "-550,-50,150", "--end", "-1,-2,-3"],
            ["--start=-550,-50,150", "--end=-1,-2,-3"],
        ),
        (["--depth", "-1e-3"], ["--depth=-1e-3"]),
        (["--normal=-1,0,0", "-1,0,0"], ["--normal=-1,0,0", "-1,0,0"]),
        (["--normal", "-x,0,1"], ["--normal", "-x,0,1"]),  # not numbers: left to argparse
        (["-h", "-1,0,0"], ["-h", "-1,0,0"]),  # a short option: no value of usoctl
        (["--", "--normal", "-1,0,0"], ["--", "--normal", "-1,0,0"]),
        (["file", "-1,0,0"], ["file", "-1,0,0"]),
    ],
)
def test_join_negative_values(argv, joined):
    assert join_negative_values(argv) == joined


@fuzz_settings(40)
@given(st.lists(st.one_of(WORDS, VECTORS, st.sampled_from(["--v", "--flag", "--"])), max_size=6))
def test_joining_keeps_every_word(argv):
    """The words are only ever glued to the option before them, never lost or reordered."""
    joined = join_negative_values(argv)
    assert "".join(w.replace("=", "") for w in joined) == "".join(w.replace("=", "") for w in argv)
    for word in joined:
        assert not (is_negative_numbers(word) and word.startswith("--"))


def test_a_flag_refuses_a_negative_vector_by_name(capsys):
    parser = OneLineParser(prog="p")
    parser.add_argument("--flag", action="store_true")
    parser.add_argument("--v")
    assert parser.parse_args(["--v", "-1,2,3"]).v == "-1,2,3"
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["--flag", "-1,2,3"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--flag" in err, err


# -- what the fuzzing found (each once a traceback) -------------------------------------------


@pytest.mark.parametrize(
    ("argv", "names"),
    [
        # argparse takes --flag=-- for an empty list (a TypeError downstream)
        (["run", "--tick-ms=--"], ["--tick-ms", "'--'"]),
        (["analyze", "t.csv", "--start=--"], ["--start"]),
        # the square of a noise of 1e154 overflows
        (["calibrate", "pivot", "p.csv", "--noise-mm", "1.3e154"], ["--noise-mm", "0 to 100 mm"]),
        (["calibrate", "hand-eye", "p.csv", "--robot-noise-deg", "1e200"], ["--robot-noise-deg"]),
        # 1e302 depth bins
        (["analyze", "t.csv", "--bin-mm", "1e-300"], ["--bin-mm", "0.01 to 1000 mm"]),
        # a name too long for the file system (255 bytes)
        (["replay", "a" * 300], ["File name too long"]),
        (["replay", "log", "--plot", "a" * 300], ["--plot", "File name too long"]),
        (["analyze", "a" * 300, *LINE_ARGS], ["File name too long"]),
    ],
)
def test_found_arguments(tmp_path, capsys, monkeypatch, argv, names):
    monkeypatch.chdir(tmp_path)
    with stop_after_checks("usoctl.runtime.cut:build_cut"):
        code, _, err = cli(capsys, argv)
    assert code == 2, err
    for name in names:
        assert name in err, (name, err)
