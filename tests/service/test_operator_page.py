"""The operator page in a real browser (Debian's headless Chromium via Selenium) against a real server.

The page shows a posted scan (its id, its rack grid with the tube types), follows new results by itself, opens an
older result from the recent list, and renames / merges types so that the library (GET /v1/types) changes and the
change survives a reload. A second test runs the server with --token and opens the page with #token=...
"""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")

if not CHROMIUM.is_file() or not CHROMEDRIVER.is_file():
    pytest.skip(f"needs {CHROMIUM} and {CHROMEDRIVER} (apt-get install chromium chromium-driver)",
                allow_module_level=True)
pytest.importorskip("selenium")
pytest.importorskip("fastapi")
uvicorn = pytest.importorskip("uvicorn")

from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

#: Simulated scan scene (seed, index) with few tubes (10) of several types (4): a quick scan that fills the library.
SCAN = {"seed": 3, "index": 4}
WAIT_S = 20


# ---- HTTP ------------------------------------------------------------------------------------------------------
def call(url: str, method: str = "GET", body: dict | bytes | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, Any]:
    hdrs = dict(headers or {})
    if isinstance(body, dict):
        body = json.dumps(body).encode()
        hdrs.setdefault("Content-Type", "application/json")
    req = urllib.request.Request(url, data=body, method=method, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def upload(url: str, folder: Path, headers: dict[str, str] | None = None) -> tuple[int, Any]:
    """POST the frame folder's rgb/depth/camera as multipart/form-data."""
    boundary = "operator-page-test-4c1a"
    body = b""
    for field, name in (("camera", "camera.json"), ("rgb", "rgb.png"), ("depth", "depth.png")):
        body += (f'--{boundary}\r\nContent-Disposition: form-data; name="{field}"; filename="{name}"\r\n'
                 f"Content-Type: application/octet-stream\r\n\r\n").encode() + (folder / name).read_bytes() + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    return call(url, "POST", body, {**(headers or {}), "Content-Type": f"multipart/form-data; boundary={boundary}"})


def start_token_server(data: Path, token: str) -> tuple[str, Any, threading.Thread]:
    from cellsight.service.app import create_app
    from cellsight.service.vision import ServiceConfig

    server = uvicorn.Server(uvicorn.Config(create_app(ServiceConfig(data=data, token=token)), host="127.0.0.1",
                                           port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not (server.started and server.servers):
        assert time.time() < deadline and thread.is_alive(), "server did not start"
        time.sleep(0.02)
    return f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}", server, thread


# ---- browser ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory):
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    profile = tmp_path_factory.mktemp("chromium-profile")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
              "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
              f"--user-data-dir={profile}", "--window-size=1400,1000"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # An explicit driver path: Selenium Manager never runs (and never downloads anything).
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def wait_for(driver: Any, cond: Any, what: str, timeout: float = WAIT_S) -> Any:
    def check(d: Any) -> Any:
        try:
            return cond(d)
        except Exception:  # element replaced by a re-render meanwhile: try again
            return False

    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.1).until(check)
    except Exception:
        status = driver.execute_script("const s = document.getElementById('status'); return s && s.textContent")
        raise AssertionError(f"timed out waiting for {what} (page status line: {status!r})") from None


def attr(driver: Any, css: str, name: str) -> str | None:
    return driver.execute_script(
        "const e = document.querySelector(arguments[0]); return e ? e.getAttribute(arguments[1]) : null;", css, name)


def text(driver: Any, css: str) -> str | None:
    return driver.execute_script("const e = document.querySelector(arguments[0]); return e ? e.textContent : null;",
                                 css)


def shown(driver: Any, cell: str) -> str | None:
    return attr(driver, f"#latest-{cell}", "data-result-id")


def severe_console_errors(driver: Any) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def grid_state(driver: Any) -> list[tuple[int, int, int, str | None]]:
    return driver.execute_script("""
      return [...document.querySelectorAll('#rack-grid td')].map(td =>
        [Number(td.dataset.row), Number(td.dataset.col), Number(td.dataset.occupied), td.dataset.typeId ?? null]);
    """)


# ---- tests -----------------------------------------------------------------------------------------------------
def test_page_shows_results_follows_new_ones_and_renames_types(server, rack_frame, browser):
    code, scan = call(server.url + "/v1/tuberack/scan", "POST", SCAN)
    assert code == 200, scan
    assert scan["status"] == "ok", scan
    code, lib = call(server.url + "/v1/types")
    types = sorted(t["id"] for t in lib["types"])
    assert len(types) >= 3, lib

    browser.get_log("browser")  # drop whatever an earlier page logged
    browser.get(server.url + "/")
    wait_for(browser, lambda d: shown(d, "tuberack") == scan["id"], "the scan in #latest-tuberack")
    assert attr(browser, "#latest-tuberack .result-id", "data-result-id") == scan["id"]
    assert text(browser, "#latest-tuberack .summary") == scan["summary"]
    assert browser.find_elements(By.CSS_SELECTOR, f'#recent li[data-result-id="{scan["id"]}"]')
    wait_for(browser, lambda d: d.execute_script("const i = document.querySelector('#latest-tuberack img.overlay');"
                                                 "return i.complete && i.naturalWidth > 0"), "the overlay image")

    # The rack grid is the scan's: rows x cols cells, occupied where the scan says, with its type ids.
    expected = sorted((s["row"], s["col"], int(s["occupied"]),
                       None if s.get("type_id") is None else str(s["type_id"])) for s in scan["slots"])
    assert len(expected) == scan["rows"] * scan["cols"]
    assert sorted(tuple(c) for c in grid_state(browser)) == expected
    assert any(c[3] is not None for c in expected)

    # The type library: one row per type, cap thumbnails where the server has one.
    wait_for(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#types tr[data-type-id]")) == len(types),
             "the type rows")
    for t in lib["types"]:
        img = browser.find_element(By.CSS_SELECTOR, f'#types [data-type-id="{t["id"]}"] img.thumb')
        if t["thumbnail"]:
            wait_for(browser, lambda d, img=img: d.execute_script(
                "return arguments[0].complete && arguments[0].naturalWidth > 0", img) and img.is_displayed(),
                f"the thumbnail of type {t['id']}")
        else:
            assert not img.is_displayed()

    # Rename a type in the page: the library has the new name, the grid shows it, and it survives a reload.
    tid, name = types[0], "EDTA lavender 13x75"
    box = browser.find_element(By.CSS_SELECTOR, f'[data-type-id="{tid}"] input.rename')
    box.send_keys(name)
    browser.find_element(By.CSS_SELECTOR, f'[data-type-id="{tid}"] button.rename').click()
    wait_for(browser, lambda d: text(d, f'#types [data-type-id="{tid}"] .name') == name, "the new name in the table")
    assert {t["id"]: t["name"] for t in call(server.url + "/v1/types")[1]["types"]}[tid] == name
    wait_for(browser, lambda d: text(d, f'#rack-grid td[data-type-id="{tid}"] .tname') == name,
             "the new name in the rack grid")
    browser.refresh()
    wait_for(browser, lambda d: text(d, f'#types [data-type-id="{tid}"] .name') == name, "the name after a reload")

    # Merge two types with the merge control: the dropped one leaves the library and the page.
    keep, drop = types[1], types[2]
    browser.execute_script("""
      document.getElementById('merge-keep').value = arguments[0];
      document.getElementById('merge-drop').value = arguments[1];""", str(keep), str(drop))
    browser.find_element(By.ID, "merge-btn").click()
    wait_for(browser, lambda d: not d.find_elements(By.CSS_SELECTOR, f'#types [data-type-id="{drop}"]'),
             "the dropped type to leave the table")
    after = {t["id"]: t for t in call(server.url + "/v1/types")[1]["types"]}
    assert drop not in after and keep in after
    kept = {t["id"]: t for t in lib["types"]}
    assert after[keep]["n_observations"] == kept[keep]["n_observations"] + kept[drop]["n_observations"]

    # A new result shows up by itself (polling, no reload) ...
    code, occ = upload(server.url + "/v1/tuberack/occupancy", rack_frame)
    assert code == 200, occ
    wait_for(browser, lambda d: shown(d, "tuberack") == occ["id"], "the new occupancy result to replace the scan")
    wait_for(browser, lambda d: d.find_elements(By.CSS_SELECTOR, f'#recent li[data-result-id="{occ["id"]}"]'),
             "the new result in the recent list")
    assert sum(c[2] for c in grid_state(browser)) == sum(map(sum, occ["occupancy"]))

    # ... and clicking an older id in the recent list shows that one until "show latest".
    browser.find_element(By.CSS_SELECTOR, f'#recent li[data-result-id="{scan["id"]}"] button').click()
    wait_for(browser, lambda d: shown(d, "tuberack") == scan["id"], "the picked older result")
    assert attr(browser, "#latest-tuberack", "data-pinned") == "true"
    browser.find_element(By.CSS_SELECTOR, "#latest-tuberack button.follow").click()
    wait_for(browser, lambda d: shown(d, "tuberack") == occ["id"], "back to the latest result")

    assert "error" not in (attr(browser, "#status", "class") or ""), text(browser, "#status")
    assert severe_console_errors(browser) == []


def test_page_sends_the_bearer_token_from_the_fragment(tmp_path, rack_frame, browser):
    token = "op-page-token-9f2"
    url, server, thread = start_token_server(tmp_path / "data", token)
    try:
        auth = {"Authorization": f"Bearer {token}"}
        assert call(url + "/v1/results")[0] == 401
        code, occ = upload(url + "/v1/tuberack/occupancy", rack_frame, auth)
        assert code == 200, occ

        browser.get(url + "/")  # no token: the status line says so (and nothing pops up)
        wait_for(browser, lambda d: "token" in (text(d, "#status") or ""), "the 401 in the status line")
        assert "error" in attr(browser, "#status", "class")

        browser.get(url + "/#token=" + token)
        wait_for(browser, lambda d: shown(d, "tuberack") == occ["id"], "the result with the token")
        assert "token" not in browser.current_url  # taken out of the address bar (kept in localStorage)
        wait_for(browser, lambda d: d.execute_script(
            "const i = document.querySelector('#latest-tuberack img.overlay');"
            "return i.src.startsWith('blob:') && i.complete && i.naturalWidth > 0"), "the overlay as a blob URL")
        browser.refresh()
        wait_for(browser, lambda d: shown(d, "tuberack") == occ["id"], "the result after a reload (stored token)")
    finally:
        browser.execute_script("localStorage.clear()")
        server.should_exit = True
        thread.join(30)
