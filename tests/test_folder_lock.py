"""One job per output folder: a second run into a folder in use fails at once with a clear error,
and the lock does not outlive its process (not even ``kill -9``)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from jaxdem.cli import main
from jaxdem.io.folder_lock import FolderBusyError, folder_lock

SMALL = ["--material", "sawdust", "--particles", "100", "--duration", "0.4", "--settle", "0.05", "--no-progress"]


def test_a_second_aor_run_into_a_busy_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    with folder_lock(out):  # stands for a first run still writing into the folder
        with pytest.raises(FolderBusyError):
            with folder_lock(out):
                pass
        rc = main(["aor", *SMALL, "--out", str(out)])
        assert rc == 2
        assert "is in use by another jaxdem process" in capsys.readouterr().err
        assert list(out.iterdir()) == []  # refused before anything was written
    with folder_lock(out):  # released with the block
        pass


def test_the_lock_dies_with_its_process(tmp_path):
    code = (
        "import sys, time\n"
        "from jaxdem.io.folder_lock import folder_lock\n"
        f"with folder_lock({str(tmp_path)!r}):\n"
        "    print('locked', flush=True)\n"
        "    time.sleep(60)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(FolderBusyError):
            with folder_lock(tmp_path):
                pass
    finally:
        holder.kill()  # SIGKILL: no cleanup code runs
        holder.wait()
    for _ in range(50):  # the kernel drops the lock with the last descriptor
        try:
            with folder_lock(tmp_path):
                break
        except FolderBusyError:
            time.sleep(0.1)
    else:
        pytest.fail("the lock outlived its process")
