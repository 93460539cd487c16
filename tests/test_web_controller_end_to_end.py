"""The web page drives the real programs: `mac-run --controller web://...` (a replay tub as
the camera, the spy bridge logging every command it is handed, from its own process) and
`mac-sil drive --controller web://...` (the simulated car, recording a training tub).
The browser opens the URL the program printed, as a person would.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By

from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY, TubReader
from tests.runtime_fixtures import SPY_MAIN, read_spy_log, write_replay_tub
from tests.web_fixtures import MISSING_BROWSER, Browser, wait_for

pytestmark = pytest.mark.skipif(MISSING_BROWSER is not None, reason=str(MISSING_BROWSER))

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "web controller: "
LOST_WITHIN_NS = 250_000_000


class Program:
    """A program under test; its stdout is read on a thread so it never blocks on a pipe."""

    def __init__(self, *command: str) -> None:
        self.process = subprocess.Popen(
            command,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[str] = []
        self.errors: list[str] = []
        self._readers = [
            threading.Thread(target=self._read, args=(self.process.stdout, self.lines)),
            threading.Thread(target=self._read, args=(self.process.stderr, self.errors)),
        ]
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _read(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))

    def page_url(self) -> str:
        """The first address the program printed."""

        def printed():
            assert self.process.poll() is None, "\n".join(self.errors)
            return next(
                (line[len(PREFIX) :] for line in self.lines if line.startswith(PREFIX)), None
            )

        return wait_for(printed, timeout_s=60, what="the web controller's line")

    def stop(self, signal_number: int) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal_number)
        try:
            code = self.process.wait(30)
        finally:
            if self.process.poll() is None:
                self.process.kill()
            for reader in self._readers:
                reader.join(5)
        return code


@pytest.fixture(scope="module")
def browser():
    session = Browser()
    yield session
    session.close()


def drive_page(web, url: str) -> None:
    web.get(url)
    wait_for(
        lambda: web.find_element(By.ID, "role").get_attribute("data-role") == "driver",
        timeout_s=30,
        what="the page to drive",
    )
    wait_for(
        lambda: int(web.find_element(By.ID, "camera").get_attribute("data-frames")) >= 5,
        timeout_s=30,
        what="camera frames from the program",
    )


def press(web, keys: str) -> None:
    ActionChains(web).send_keys(keys).perform()


def check_lost_after_close(records: list[dict]) -> None:
    """The tick records after the page closed: neutral from the last tick the human drove
    on, and reason controller_lost within 250 ms of it and from then on. Before that, the
    page may still have let go of its sticks as it lost focus (its last message, neutral):
    those ticks are `ok` with the human's input at zero."""
    driving = [i for i, record in enumerate(records) if record["user/throttle"] > 0]
    assert driving, "the page never drove"
    last = driving[-1]
    after = [record for record in records[last + 1 :] if record["safety/reason"] != "shutdown"]
    assert after and all(record["command/throttle"] == 0.0 for record in after)
    lost = next(
        (i for i, record in enumerate(after) if record["safety/reason"] == "controller_lost"),
        None,
    )
    assert lost is not None, "the closed page was never reported lost"
    assert all(record["safety/reason"] == "controller_lost" for record in after[lost:])
    let_go = [(r["safety/reason"], r["user/angle"], r["user/throttle"]) for r in after[:lost]]
    assert all(row == ("ok", 0, 0) for row in let_go), let_go
    gap_ns = after[lost]["loop/deadline_ns"] - records[last]["loop/deadline_ns"]
    assert gap_ns <= LOST_WITHIN_NS, f"neutral {gap_ns / 1e6:.0f} ms after the last live tick"


def test_keys_on_the_printed_page_reach_mac_runs_bridge(browser, tmp_path):
    tub = write_replay_tub(tmp_path / "camera", frames=40, height=120, width=160)
    spy = tmp_path / "spy.log"
    telemetry = tmp_path / "telemetry"
    program = Program(
        sys.executable,
        "-c",
        SPY_MAIN,
        "--controller",
        "web://127.0.0.1:0",
        "--source",
        f"replay:{tub}?loop=true",
        "--bridge",
        f"spy://{spy}",
        "--telemetry",
        str(telemetry),
        "--throttle-slew-per-tick",
        "2",
        "--duration",
        "120",
        "--quiet",
    )
    web = browser.driver
    try:
        drive_page(web, program.page_url())
        press(web, "iiiill")  # throttle stick 0.2 (x max_throttle 0.5), steering +0.2

        def handed(steering: float, throttle: float):
            return [
                event
                for event in read_spy_log(spy)
                if event["event"] == "send"
                and abs(event["steering"] - steering) < 1e-9
                and abs(event["throttle"] - throttle) < 1e-9
            ]

        wait_for(lambda: handed(0.2, 0.1), what="the bridge to be handed steering 0.2, 0.1")
        assert handed(0.2, 0.1)[0]["reason"] == "ok"
        web.get("about:blank")  # the tab goes away
        wait_for(
            lambda: any(
                event.get("reason") == "controller_lost" and event["throttle"] == 0.0
                for event in read_spy_log(spy)[-5:]
            ),
            what="neutral with reason controller_lost at the bridge",
        )
    finally:
        web.get("about:blank")
        code = program.stop(signal.SIGTERM)
    assert code == 0, "\n".join(program.errors)
    check_lost_after_close(list(TubReader(telemetry).records()))
    assert read_spy_log(spy)[-1]["event"] == "close"


def test_driving_the_simulator_from_the_page_records_a_training_tub(browser, tmp_path):
    record = tmp_path / "by_hand"
    telemetry = tmp_path / "telemetry"
    program = Program(
        sys.executable,
        "-m",
        "sim_harness.cli",
        "drive",
        "--controller",
        "web://127.0.0.1:0",
        "--track",
        "mini_monaco",
        "--record",
        str(record),
        "--telemetry",
        str(telemetry),
        "--duration",
        "300",
    )
    web = browser.driver
    try:
        drive_page(web, program.page_url())
        assert not web.find_element(By.CSS_SELECTOR, '#mode option[value="local"]').is_enabled()
        press(web, "r")
        press(web, "iiiij")
        records = web.find_element(By.ID, "records")
        wait_for(lambda: int(records.text) >= 30, timeout_s=60, what="30 records on the page")
        press(web, "r")
        wait_for(
            lambda: web.find_element(By.ID, "record").get_attribute("data-on") == "false",
            what="recording off",
        )
        web.get("about:blank")
    finally:
        web.get("about:blank")
        code = program.stop(signal.SIGINT)
    assert code == 0, "\n".join(program.errors)
    reader = TubReader(record)
    tub = list(reader.records())
    assert len(tub) >= 30
    assert any(line.startswith(f"recorded {len(tub)} records") for line in program.lines)
    for row in tub:
        image = reader.image(row, IMAGE_KEY)
        assert image.ndim == 3 and image.shape[2] == 3
        assert reader.depth(row, DEPTH_KEY).shape == image.shape[:2]
        assert row["user/mode"] == "user"
    labels = {(row["user/angle"], row["user/throttle"]) for row in tub}
    assert (-0.1, 0.1) in labels  # the page's stick after max_throttle: what training learns
    check_lost_after_close(list(TubReader(telemetry).records()))
