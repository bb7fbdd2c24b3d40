"""The registration service as its own process, for the benchmarks that stream to it or kill it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["start_service", "stop_service"]


def start_service(session: Path, timeout: float = 180.0, extra: tuple[str, ...] = ()):
    """``python -m fusion.cli.service`` on free loopback ports; ``(process, its hello JSON)``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[2]),
                                         env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-m", "fusion.cli.service", "--session", str(session),
                             "--port", "0", "--http-port", "0", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, encoding="utf-8", env=env)
    result: dict = {}

    def read_line():
        result["line"] = proc.stdout.readline()

    t = threading.Thread(target=read_line, daemon=True)
    t.start()
    t.join(timeout)
    line = result.get("line", "")
    if not line:
        proc.kill()
        err = proc.stderr.read()[-2000:] if proc.stderr else ""
        raise RuntimeError(f"service did not start: {err}")
    doc = json.loads(line)
    return proc, doc


def stop_service(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGTERM (the service shuts down cleanly), then SIGKILL if it has not ended in ``timeout``."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
