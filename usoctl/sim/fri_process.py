"""The simulated controller as a separate process, for tests and benchmarks.

A real KUKA controller is another computer: running ``usoctl sim-robot`` in its own process
keeps its timing (and its GIL) apart from the client's.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import IO


def child_env() -> dict[str, str]:
    """Environment for a child Python that imports the same usoctl as this process.

    The folder holding the ``usoctl`` package goes on ``PYTHONPATH`` only when it is not an
    installed one (a source tree run without installing).
    """
    env = dict(os.environ)
    spec = importlib.util.find_spec("usoctl")
    if spec is None or spec.origin is None:
        return env
    package_parent = Path(spec.origin).resolve().parents[1]
    installed = any(part in ("site-packages", "dist-packages") for part in package_parent.parts)
    if not installed:
        old = env.get("PYTHONPATH")
        env["PYTHONPATH"] = str(package_parent) + (os.pathsep + old if old else "")
    return env


class SimRobotProcess:
    """``usoctl sim-robot`` in a subprocess (tests, benches); a context manager that always
    ends the process.

    Args:
        client_port: UDP port of the FRI client on ``host``.
        options: Further sim-robot options, e.g. ``["--send-period-ms", "1"]``.
        stats_path: Where the child writes its ``--stats`` JSON (``None``: no stats).
        host: The client's address (loopback).
    """

    def __init__(self, client_port: int, options=(), stats_path=None, host: str = "127.0.0.1"):
        import subprocess

        cmd = [sys.executable, "-m", "usoctl.cli.sim_robot", "sim-robot"]
        cmd += ["--client", f"{host}:{client_port}"]
        self.stats_path = Path(stats_path) if stats_path is not None else None
        if self.stats_path is not None:
            cmd += ["--stats", str(self.stats_path)]
        cmd += [str(o) for o in options]
        self.stderr = ""
        self._log: IO[bytes] | None = None
        err: int | IO[bytes] = subprocess.DEVNULL
        if self.stats_path is not None:
            self._log = err = open(self.stats_path.with_suffix(".log"), "w+b")
        try:
            self.proc = subprocess.Popen(
                cmd, env=child_env(), stdout=subprocess.DEVNULL, stderr=err
            )
        except BaseException:
            if self._log is not None:
                self._log.close()
            raise

    def kill(self) -> None:
        """Kill the process at once (no stats): the controller "dies"."""
        self.proc.kill()

    def close(self, timeout_s: float = 5.0) -> int | None:
        """Ask the process to stop (SIGTERM), wait, kill it if it does not; return its code."""
        import subprocess

        try:
            if self.proc.poll() is None:
                self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            if self._log is not None:
                self._log.seek(0)
                self.stderr = self._log.read().decode(errors="replace")
                self._log.close()
                self._log = None
        return self.proc.returncode

    def stats(self) -> dict:
        """The child's ``--stats`` JSON (after :meth:`close`)."""
        if self.stats_path is None or not self.stats_path.is_file():
            return {}
        return json.loads(self.stats_path.read_text())

    def __enter__(self) -> SimRobotProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
