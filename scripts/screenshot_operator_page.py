"""Screenshot of the operator page with realistic results on it -> docs/img/operator_page.png.

Starts the vision server (simulated camera and arm) on a temp data folder, runs a tube-rack scan (which fills the
type library), a pick plan and an HDD analysis from the simulated camera, names two of the discovered tube types
after the simulator's catalogue (majority vote over the slots, so the names are the true ones), opens the page in
Debian's headless Chromium and writes the PNG.

    .venv/bin/python scripts/screenshot_operator_page.py [--out docs/img/operator_page.png]

Needs /usr/bin/chromium and /usr/bin/chromedriver (Selenium Manager is never used). Takes about a minute.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
ROOT = Path(__file__).resolve().parents[1]


def start_server(data: Path, seed: int) -> tuple[str, Any, threading.Thread]:
    import uvicorn

    from cellsight.service.app import create_app
    from cellsight.service.vision import ServiceConfig

    server = uvicorn.Server(uvicorn.Config(create_app(ServiceConfig(data=data, seed=seed)), host="127.0.0.1",
                                           port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not (server.started and server.servers):
        if time.time() > deadline or not thread.is_alive():
            raise RuntimeError("the server did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    return f"http://127.0.0.1:{port}", server, thread


def call(url: str, method: str = "GET", body: dict | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=300) as r:
        return json.loads(r.read())


def true_type_names(scan: dict, seed: int, index: int) -> dict[int, str]:
    """Library type id -> the simulator's catalogue name most of its slots hold (ground truth of scene seed/index)."""
    from cellsight.sim.scenes.tuberack import make_tuberack_scene

    gt = make_tuberack_scene(seed, index, None, None).ground_truth()["types"]
    votes: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)
    for s in scan["slots"]:
        if s.get("type_id") is not None and gt[s["row"]][s["col"]]:
            votes[s["type_id"]][gt[s["row"]][s["col"]]] += 1
    return {tid: c.most_common(1)[0][0] for tid, c in votes.items()}


def make_driver(width: int, height: int, profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
              "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
              f"--user-data-dir={profile}", f"--window-size={width},{height}", "--hide-scrollbars"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)


def wait_rendered(driver: Any, ids: list[str], timeout: float = 30) -> None:
    """Until every cell panel shows its result and every visible image has loaded."""
    js = """
      const ids = arguments[0];
      const shown = [...document.querySelectorAll('.cell')].map(p => p.dataset.resultId);
      const imgs = [...document.querySelectorAll('img')].filter(i => i.getAttribute('src'));
      return document.body.dataset.ready === 'true' && ids.every(i => shown.includes(i))
        && imgs.length > 0 && imgs.every(i => i.complete);
    """
    deadline = time.time() + timeout
    while not driver.execute_script(js, ids):
        if time.time() > deadline:
            raise RuntimeError("the page did not render the results in time")
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "operator_page.png")
    ap.add_argument("--seed", type=int, default=0, help="scan scene seed")
    ap.add_argument("--index", type=int, default=3, help="scan scene index (0/3: 30 tubes of 4 types)")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--name", type=int, default=2, help="how many discovered types to name")
    args = ap.parse_args(argv)
    for exe in (CHROMIUM, CHROMEDRIVER):
        if not exe.is_file():
            print(f"{exe} is missing (apt-get install chromium chromium-driver)", file=sys.stderr)
            return 2

    with tempfile.TemporaryDirectory(prefix="cellsight-shot-") as tmp:
        url, server, thread = start_server(Path(tmp) / "data", args.seed)
        try:
            t0 = time.time()
            plan = call(url + "/v1/depalletize/plan", "POST", {"capture": True})
            pred = call(url + "/v1/disassembly/predicates", "POST", {"capture": True})
            scan = call(url + "/v1/tuberack/scan", "POST", {"seed": args.seed, "index": args.index})
            print(f"results in {time.time() - t0:.1f} s: scan {scan['id']} ({scan['summary']}), "
                  f"plan {plan['id']} ({plan['summary']}), predicates {pred['id']} ({pred['summary']})")
            names = true_type_names(scan, args.seed, args.index)
            for tid in sorted(names)[: args.name]:
                call(f"{url}/v1/types/{tid}", "PATCH", {"name": names[tid]})

            driver = make_driver(args.width, 1000, Path(tmp) / "chrome")
            try:
                driver.get(url + "/")
                wait_rendered(driver, [scan["id"], plan["id"], pred["id"]])
                # Size the window so that the viewport (what the screenshot holds) is the whole page, no more.
                for _ in range(3):
                    inner, full, outer = driver.execute_script(
                        "return [innerHeight, Math.ceil(document.querySelector('main').getBoundingClientRect()"
                        ".bottom + scrollY), outerHeight]")
                    if inner == full:
                        break
                    driver.set_window_size(args.width, min(int(full + outer - inner), 4000))
                    time.sleep(0.3)
                wait_rendered(driver, [scan["id"], plan["id"], pred["id"]])
                args.out.parent.mkdir(parents=True, exist_ok=True)
                driver.save_screenshot(str(args.out))
            finally:
                driver.quit()
        finally:
            server.should_exit = True
            thread.join(30)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
