"""``torchpt view`` as a command: a port in use, a scene that fails to load, Ctrl-C."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchpt.cli import main
from torchpt.errors import TorchptError
from torchpt.view.cli import check_port

ROOT = Path(__file__).resolve().parents[2]


def listening_socket():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


def test_check_port_names_a_port_in_use():
    with listening_socket() as s:
        port = s.getsockname()[1]
        with pytest.raises(TorchptError, match=f"port {port} on 127.0.0.1 is in use.*--port"):
            check_port("127.0.0.1", port)
    check_port("127.0.0.1", port)  # free again


def test_command_with_a_port_in_use_prints_one_line(capsys):
    pytest.importorskip("viser")
    with listening_socket() as s:
        port = s.getsockname()[1]
        assert main(["view", "--port", str(port), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"torchpt: error: port {port} on 127.0.0.1 is in use: pick another with --port N "
                   "(or stop what holds it, e.g. another torchpt view)"]


def test_without_viser_the_command_says_how_to_install_it(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser raises ImportError
    assert main(["view", "--port", "0", "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[view]"' in err and "Traceback" not in err


def test_bad_denoise_settings_file_fails_before_serving(tmp_path, capsys):
    bad = tmp_path / "d.yaml"
    bad.write_text("denoise: {levels: -3}\n")
    assert main(["view", "--denoise-settings", str(bad), "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "levels" in err[0]


def _start(args, port):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "torchpt", "view", *args, "--port", str(port), "--device", "cpu",
                             "--height", "8"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_scene_is_one_line_and_ctrl_c_stops_cleanly(tmp_path):
    pytest.importorskip("viser")
    port = _free_port()
    proc = _start([str(tmp_path / "missing.yaml")], port)
    try:
        first = proc.stdout.readline()  # the URL line comes once the server listens
        assert first.strip() == f"torchpt: viewer at http://localhost:{port}"
        second = proc.stdout.readline()
        assert f"ssh -L {port}:localhost:{port}" in second
        err_line = proc.stderr.readline()
        assert err_line.startswith("torchpt: error: ") and "missing.yaml" in err_line and "not found" in err_line
        time.sleep(0.5)
        assert proc.poll() is None  # the page stays up to show the error and take another scene
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "torchpt: viewer stopped"
    assert "viser" not in out  # viser's own banner is replaced by the lines above
