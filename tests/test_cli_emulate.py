"""``swarmd emulate``: a bad --link or a taken --port is one line, and a link in use is kept."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swarmd.cli import main
from swarmd.emulators.dw3000 import Dw3000Emulator, LoopbackRadio


def _one_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err.strip()


def test_a_link_in_a_missing_directory_is_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "dw3000", "--standalone", "--link", "/nonexistent-swarmd/dw"]) == 2
    assert _one_error(capsys) == "swarmd emulate: error: --link: no directory '/nonexistent-swarmd'"


@pytest.mark.parametrize("kind", ["file", "directory"])
def test_a_link_that_is_not_a_symlink_is_left_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    path = tmp_path / "dw"
    path.mkdir() if kind == "directory" else path.write_text("data")
    assert main(["emulate", "dw3000", "--standalone", "--link", str(path)]) == 2
    assert _one_error(capsys).endswith(f"--link: {path} exists and is not a symlink")
    assert path.is_dir() if kind == "directory" else path.read_text() == "data"


def test_a_stale_link_is_replaced(tmp_path: Path) -> None:
    link = tmp_path / "dw"
    link.symlink_to("/dev/pts/swarmd-gone")  # an emulator that died without cleaning up

    async def go() -> None:
        emu = Dw3000Emulator(lambda address: LoopbackRadio(), link=link)
        path = await emu.start()
        try:
            assert os.readlink(link) == path
        finally:
            await emu.close()

    asyncio.run(go())
    assert not link.is_symlink()


def test_a_link_another_emulator_holds_is_refused_and_kept(tmp_path: Path) -> None:
    link = tmp_path / "dw"
    cmd = [sys.executable, "-m", "swarmd", "emulate", "dw3000", "--standalone", "--link", str(link)]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20
        while not link.is_symlink() and time.monotonic() < deadline:
            assert first.poll() is None, first.communicate()
            time.sleep(0.05)
        pty = os.readlink(link)
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)
        assert second.returncode == 1
        assert second.stderr == (
            f"swarmd emulate: error: --link: {link} is held by another emulator (-> {pty})\n"
        )
        assert os.readlink(link) == pty and first.poll() is None
        first.send_signal(signal.SIGTERM)
        assert first.wait(timeout=10) == 0
        assert not link.is_symlink()
    finally:
        first.kill()
        first.communicate()


def test_a_crazyflie_port_in_use_is_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        argv = ["emulate", "crazyflie", "--standalone", "--address", "3", "--port", str(port)]
        assert main(argv) == 1
    assert _one_error(capsys) == (
        f"swarmd emulate: error: --port: udp 127.0.0.1:{port}: Address already in use"
    )
