"""``swarmd dashboard`` end to end: a real headless browser on the page of a running swarm.

Debian's chromium (``/usr/bin/chromium``, which ``make test`` installs when it can)
driven by Playwright: the page loads, every node of the swarm appears in the table
and on the map, the chosen pair's distances keep coming (and agree with the truth),
nothing is fetched from anywhere but the dashboard itself, and a screenshot is
left in ``test-artifacts/dashboard.png``.
"""

from __future__ import annotations

import asyncio
import re
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swarmd.daemon import free_port
from swarmd.dashboard.server import Hub, parse_http
from swarmd.observe import Sample
from tests.demo_swarm import ROOT, demo_swarm, stop, swarmd, wait_port

CHROMIUM = Path("/usr/bin/chromium")
SWARM = "dash"
NODES = [1, 2, 3, 4]
#: The flags Debian's chromium needs here: no sandbox as root, no network of its own.
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
ARTIFACTS = ROOT / "test-artifacts"


def test_parse_http() -> None:
    assert parse_http("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http("[::1]:0") == ("::1", 0)
    for bad in ("8080", "host:", ":80", "host:http", "host:70000"):
        with pytest.raises(ValueError):
            parse_http(bad)


def test_a_port_in_use_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    from swarmd.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["dashboard", "--http", f"127.0.0.1:{port}", "--duration", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"swarmd dashboard: error: cannot serve on 127.0.0.1:{port}")
    assert err.count("\n") == 1
    assert main(["dashboard", "--http", "localhost"]) == 2


def test_each_client_gets_the_distances_it_has_not_seen_once() -> None:
    hub = Hub("s")
    ns = time.time_ns()

    def range_sample(seq: int) -> Sample:
        body = (f'{{"node": 1, "t": {ns / 1e9 + seq * 0.01}, "peer": 2, "distance_m": 1.5, '
                f'"kind": "regular", "seq": {seq}, "tof_ticks": 320}}')  # fmt: skip
        return Sample("swarmd/s/1/range", body.encode(), False, ns)

    for seq in (1, 2, 3):
        hub.apply(range_sample(seq))
    import json

    text, cursor = hub.message(0, ns / 1e9)
    assert [row[3] for row in json.loads(text)["ranges"]] == [1.5, 1.5, 1.5]
    hub.apply(range_sample(4))
    text, cursor = hub.message(cursor, ns / 1e9)
    assert len(json.loads(text)["ranges"]) == 1
    text, _ = hub.message(cursor, ns / 1e9)
    assert json.loads(text)["ranges"] == []


async def test_a_stalled_page_delays_no_other_and_is_dropped() -> None:
    """Updates go to every page at once; one that does not take its update in time is dropped."""

    class Page:
        def __init__(self, stalls: bool) -> None:
            self.stalls = stalls
            self.got: list[str] = []
            self.closed = False

        async def send_text(self, text: str) -> None:
            if self.stalls:
                await asyncio.Event().wait()  # never taken
            self.got.append(text)

        async def close(self) -> None:
            self.closed = True

    hub = Hub("s")
    stalled, fine = Page(stalls=True), Page(stalls=False)
    hub.clients = {stalled: 0, fine: 0}
    sending = asyncio.ensure_future(hub.send_all(time.time()))
    for _ in range(10):
        await asyncio.sleep(0)
    assert len(fine.got) == 1 and not sending.done()  # served while the other still stalls
    await sending  # the stalled page times out (SEND_TIMEOUT_S) and is dropped
    assert list(hub.clients) == [fine] and stalled.closed


def test_the_page_needs_nothing_from_outside() -> None:
    static = ROOT / "swarmd" / "dashboard" / "static"
    for path in static.iterdir():
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", path.read_text()), path


@pytest.fixture(scope="module")
def dashboard(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    if not CHROMIUM.exists():
        pytest.skip("no /usr/bin/chromium (make test installs Debian's chromium when run as root)")
    pytest.importorskip("playwright.sync_api", reason="playwright is a dev dependency")
    tmp = tmp_path_factory.mktemp("dashboard")
    with demo_swarm(SWARM, len(NODES), tmp) as endpoint:
        port = free_port()
        proc = swarmd("dashboard", "--connect", endpoint, "--swarm", SWARM,
                      "--http", f"127.0.0.1:{port}")  # fmt: skip
        try:
            wait_port(port, 20.0, proc)
            yield f"http://127.0.0.1:{port}/"
        finally:
            assert stop(proc) == 0


def latest(page: Any) -> tuple[float, float, float]:
    """(time, distance, truth) of the newest distance of the chosen pair."""
    label = page.locator("#pair-latest")
    match = re.fullmatch(r"([-0-9.]+) m \(truth ([0-9.]+) m\)", label.text_content() or "")
    assert match, label.text_content()
    return float(label.get_attribute("data-t")), float(match[1]), float(match[2])


def test_a_browser_shows_every_node_and_live_distances(dashboard: str, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True,
            args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 960},
        )  # fmt: skip
        try:
            page = context.new_page()
            requests: list[str] = []
            errors: list[str] = []
            page.on("request", lambda r: requests.append(r.url))
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(dashboard)
            page.wait_for_selector("#status[data-state=live]", timeout=20_000)
            page.wait_for_function(
                f"document.querySelectorAll('#health tbody tr').length == {len(NODES)}"
                f" && document.getElementById('map').dataset.nodes == '{len(NODES)}'"
                " && document.getElementById('pair').value != ''"
                # Liveliness may come after a node's first payloads: wait for it too.
                " && [...document.querySelectorAll('#health tbody tr')].every("
                "r => r.querySelectorAll('td')[1].textContent == 'yes')",
                timeout=20_000,
            )
            rows = page.locator("#health tbody tr")
            assert [rows.nth(i).get_attribute("data-node") for i in range(rows.count())] == [
                str(n) for n in NODES
            ]
            for i in range(rows.count()):
                assert rows.nth(i).locator("td").nth(1).text_content() == "yes"
            # A pair is chosen by itself (whichever ranged first); then pick 1-2.
            assert page.locator("#pair").input_value() != ""
            page.select_option("#pair", "1-2")
            page.wait_for_function(
                "document.getElementById('pair-latest').dataset.t", timeout=10_000
            )
            t1, d1, truth1 = latest(page)
            points1 = int(page.locator("#plot").get_attribute("data-points") or 0)
            page.wait_for_function(
                f"Number(document.getElementById('pair-latest').dataset.t) > {t1}"
                f" && Number(document.getElementById('plot').dataset.points) > {points1}",
                timeout=10_000,
            )
            t2, d2, truth2 = latest(page)
            points2 = int(page.locator("#plot").get_attribute("data-points") or 0)
            assert t2 > t1 and points2 > points1 > 0
            assert abs(d1 - truth1) < 0.3 and abs(d2 - truth2) < 0.3
            # Another pair can be chosen, and is drawn from its own history.
            page.select_option("#pair", "3-4")
            assert int(page.locator("#plot").get_attribute("data-points") or 0) > 0
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
            assert not errors, errors
            host = dashboard.rstrip("/")
            outside = [u for u in requests if not (u.startswith(host) or u.startswith("data:"))]
            assert not outside, outside
        finally:
            context.close()
    assert (ARTIFACTS / "dashboard.png").stat().st_size > 10_000
