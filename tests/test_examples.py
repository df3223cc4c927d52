"""Every example of examples/ runs (in this process: the suite stays fast) and says so."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name: str, monkeypatch, capsys, *args: str) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *args])
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    return stop.value.code, capsys.readouterr().out


def test_every_example_has_a_test():
    tested = {"own_loop.py", "fake_robot.py", "stream_ticks.py", "evaluate_trial.py"}
    tested |= {"ros2_node.py", "make_sacrum_mesh.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_own_loop(monkeypatch, capsys):
    code, out = run_example("own_loop.py", monkeypatch, capsys)
    assert code == 0, out
    assert "envelope: accepted" in out and "DONE: program end" in out


def test_own_loop_example_is_the_docs():
    readme = (EXAMPLES.parent / "docs" / "embedding.md").read_text()
    code = (EXAMPLES / "own_loop.py").read_text()
    body = code[code.index("import sys") :].strip()  # all but the docstring
    assert f"```python\n{body}\n```" in readme


def test_fake_robot(monkeypatch, capsys):
    code, out = run_example("fake_robot.py", monkeypatch, capsys)
    assert code == 0, out
    assert out.startswith("completed; RMSE")


def test_stream_ticks(monkeypatch, capsys):
    code, out = run_example("stream_ticks.py", monkeypatch, capsys)
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0] == "t_s,phase,pass,state,generator,tip_z_mm,floor_margin_mm"
    rows = [line.split(",") for line in lines[1:-1]]
    assert len(rows) >= 20  # every 0.1 s of a program of more than 2 s
    assert {r[1] for r in rows} >= {"approach", "insert", "cut", "retract"}
    assert all(r[4] == "0" for r in rows if r[1] in ("approach", "retract", "return"))
    assert lines[-1].startswith("completed: True; lowest floor margin")


def test_evaluate_trial(monkeypatch, capsys):
    code, out = run_example("evaluate_trial.py", monkeypatch, capsys)
    assert code == 0, out
    first, second = out.splitlines()
    # The recorded robotic trial: 0.1 mm lateral noise, 4 mm deep, 100 mm long (its generator).
    rmse, depth = float(first.split("RMSE ")[1].split()[0]), float(first.split("depth ")[1][:4])
    assert 0.05 < rmse < 0.15 and 3.9 < depth < 4.2, first
    assert second.startswith("simulated run: RMSE") and "depth 1.000 mm" in second


def test_ros2_node_skips_cleanly_without_rclpy(monkeypatch, capsys):
    try:
        import rclpy  # noqa: F401
    except ImportError:
        code, out = run_example("ros2_node.py", monkeypatch, capsys)
        assert code == 0 and "rclpy is not installed" in out
    else:  # pragma: no cover - a machine with ROS 2
        pytest.skip("rclpy is installed: the node would spin; run it by hand against a robot")


def test_make_sacrum_mesh_makes_the_shipped_mesh(monkeypatch, capsys, tmp_path):
    from usoctl.geometry.mesh import read_mesh

    code, out = run_example("make_sacrum_mesh.py", monkeypatch, capsys, str(tmp_path / "m.stl"))
    assert code == 0, out
    assert "15600 triangles" in out
    again, shipped = (
        read_mesh(tmp_path / "m.stl"),
        read_mesh(EXAMPLES.parent / "constraints/sacrum_patch.stl"),
    )
    assert (again[0] == shipped[0]).all() and (again[1] == shipped[1]).all()
