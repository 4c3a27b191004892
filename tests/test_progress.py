"""Progress bars show only on a terminal unless forced (:mod:`ocp_toolbox.progress`, used by every bar)."""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from ocp_toolbox import InvalidInputError
from ocp_toolbox.progress import NoProgressBar, progress_bar, show_progress

ROOT = Path(__file__).resolve().parents[1]

# A tiny FBSDE training and a short closed loop; argv[1] picks the progress setting ("default" passes none).
_SCRIPT = """
import sys
import ocp_toolbox as ot
from problems import lipm

setting = {"default": None, "forced": True, "off": False}[sys.argv[1]]
given = {} if setting is None else {"progress": setting}
ocp = lipm.walking_ocp()
fb = ot.make_solver("fbsde", ocp, value_fit_iterations=2, value_fit_samples=16)
fb.train(iterations=3, batch_size=8, seed=0, **given)
lqr = ot.make_solver("lqr", ocp).controller()
ot.simulate(ocp, lqr, ocp.initial_state, progress="auto" if setting is None else setting)
print("done")
"""


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _run(setting: str, stderr) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    return subprocess.run(
        [sys.executable, "-c", _SCRIPT, setting],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
        timeout=300,
    )


def test_show_progress_rule() -> None:
    assert show_progress(None, _Terminal()) and show_progress("auto", _Terminal())
    assert not show_progress(None, io.StringIO()) and not show_progress("auto", io.StringIO())
    assert show_progress(True, io.StringIO()) and not show_progress(False, _Terminal())
    with pytest.raises(InvalidInputError, match="progress must be"):
        show_progress("yes")


def test_progress_bar_writes_only_when_shown() -> None:
    log = io.StringIO()
    bar = progress_bar(range(3), progress=None, file=log, desc="quiet")
    assert isinstance(bar, NoProgressBar) and bar.disable and list(bar) == [0, 1, 2]
    bar.set_postfix({"a": 1})
    bar.update()
    bar.close()
    assert log.getvalue() == ""
    forced = progress_bar(range(3), progress=True, file=log, desc="loud")
    assert not forced.disable  # (tqdm sets it when the bar closes, after the last item)
    assert list(forced) == [0, 1, 2]
    assert "loud" in log.getvalue()


@pytest.mark.parametrize(("setting", "shown"), [("default", False), ("off", False), ("forced", True)])
def test_bars_with_stderr_in_a_file(setting: str, shown: bool, tmp_path: Path) -> None:
    path = tmp_path / "stderr.log"
    with open(path, "w") as log:
        done = _run(setting, log)
    text = path.read_text()
    assert done.returncode == 0 and done.stdout.strip() == "done", text[-3000:]
    assert ("fbsde[" in text) == shown, text[-3000:]
    assert ("simulate LQRController" in text) == shown, text[-3000:]
    if not shown:
        assert "\r" not in text and " it/s" not in text and "it]" not in text, text[-3000:]


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_bars_by_default_on_a_terminal() -> None:
    fcntl = pytest.importorskip("fcntl")
    termios = pytest.importorskip("termios")
    master, slave = os.openpty()
    # A new pseudo-terminal is 0 columns wide, and tqdm draws nothing in zero width.
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    chunks: list[bytes] = []

    def drain() -> None:  # read while the child writes, so a full terminal buffer cannot block it
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO once the other end is closed and everything is read
                return
            if not chunk:
                return
            chunks.append(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        done = _run("default", slave)
    finally:
        os.close(slave)
    reader.join(timeout=30)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    assert done.returncode == 0, text[-3000:]
    assert "fbsde[" in text and "simulate LQRController" in text, text[-3000:]
