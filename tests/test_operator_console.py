"""The operator's keys reach a running protocol's controls over the bus, and its prompts reach the operator.

The protocol side is the real one (`_serve_control` on its own bus session, `scan/state` published); the
console reads keys from a pipe, as from a terminal, and `spinemotion scan-cmd` is the same command path."""

from __future__ import annotations

import os
import threading
import time

from typer.testing import CliRunner

from spinemotion.bus import Bus
from spinemotion.cli import build_app
from spinemotion.config import dump_config
from spinemotion.control.operator_console import run_console
from spinemotion.control.protocol import RunControl, _serve_control
from spinemotion.msgs import ScanState
from spinemotion.node import wait_for


def test_console_keys_confirm_pause_resume_abort_and_prompts_are_shown(rig_config, tmp_path) -> None:
    control, said, stop = RunControl(), [], threading.Event()
    read_fd, write_fd = os.pipe()
    keys = os.fdopen(read_fd)
    console = threading.Thread(target=run_console, args=(rig_config, stop, keys, said.append), daemon=True)
    try:
        with Bus.from_config(rig_config, "scan") as scan_bus:
            _serve_control(scan_bus, control)
            state = scan_bus.publisher("state", ScanState)
            console.start()
            operate(control, state, said, write_fd, rig_config, tmp_path)
    finally:
        stop.set()
        os.close(write_fd)  # end of input: the console's readline returns
        console.join(timeout=10.0)
        keys.close()
    assert not console.is_alive()


def operate(control: RunControl, state, said: list[str], write_fd: int, rig_config, tmp_path) -> None:
    assert wait_for(lambda: any("operator console" in s for s in said), 10.0)
    time.sleep(0.5)  # the console's subscription reaches the scan session
    state.put(ScanState(stamp_ns=time.time_ns(), step="bend_flexion", status="waiting_operator",
                        message="bend the phantom to its maximal flexion bend, then confirm"))
    assert wait_for(lambda: any("maximal flexion" in s for s in said), 10.0), said

    def key(text: str) -> None:
        os.write(write_fd, text.encode() + b"\n")

    key("")
    assert control.wait_confirm(timeout_s=10.0)
    key("p")
    assert wait_for(lambda: control.paused, 10.0)
    key("r")
    assert wait_for(lambda: not control.paused, 10.0)
    key("x")
    assert wait_for(lambda: any("unknown key 'x'" in s for s in said), 10.0)
    assert control.abort_reason is None
    key("a")
    assert wait_for(lambda: control.abort_reason == "operator console", 10.0)

    config_file = tmp_path / "rig.yaml"
    config_file.write_text(dump_config(rig_config))
    result = CliRunner().invoke(build_app(), ["scan-cmd", "pause", "--config", str(config_file)])
    assert result.exit_code == 0 and "pause: accepted" in result.output, result.output
    assert control.paused
    bad = CliRunner().invoke(build_app(), ["scan-cmd", "launch", "--config", str(config_file)])
    assert bad.exit_code != 0 and "unknown scan command 'launch'" in str(bad.exception)
