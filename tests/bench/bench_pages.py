"""Page render time with 10,000 runs in the database, and SSE latency to the browser.

Pages: median and worst of repeated requests through the real ASGI app (in-process, so
the figure is the server's own time), against a baseline measured in the same run: the
static login page, which touches no data. Targets: every page < 100 ms.

SSE: a real run on the simulated station through uvicorn; headless Chromium subscribes to
/run/events and records, for each frame, the wall-clock age of the runner event it
carries (the frame's SSE id is that event's time stamp). Target: < 0.5 s.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import AppSettings
from station.store import open_database
from station.store import users as store_users
from tests.web_seed import seed_bulk, seed_simulated_run

N_RUNS = 10_000
REPEAT = 15
PAGE_TARGET_S = 0.100
SSE_TARGET_S = 0.5
CHROMIUM = "/usr/bin/chromium"


def _timed(c: TestClient, path: str) -> tuple[float, float]:
    times = []
    for _ in range(REPEAT):
        t = time.perf_counter()
        r = c.get(path)
        times.append(time.perf_counter() - t)
        if r.status_code != 200:
            raise RuntimeError(f"{path}: HTTP {r.status_code}: {r.text[:200]}")
    return statistics.median(times), max(times)


def bench_pages(tmp: Path) -> None:
    db = open_database(tmp / "pages.db")
    t = time.perf_counter()
    seed_bulk(db, N_RUNS)
    sim_run = seed_simulated_run(db, "SN-BENCH", seed=2)
    print(f"seeded {N_RUNS} runs + 1 simulated run with raw data in "
          f"{time.perf_counter() - t:.1f} s")
    with db.write() as conn:
        store_users.create_user(conn, "ada", "admin", "admin-pw-1")
        for i in range(2000):
            store_users.audit(conn, "ada", "run.start", f"run:{i}")
    serial = db.query_one("SELECT u.serial FROM runs r JOIN units u ON u.id = r.unit_id"
                          " WHERE r.id = 5000")["serial"]
    unit_runs = [r["id"] for r in db.query(
        "SELECT r.id FROM runs r JOIN units u ON u.id = r.unit_id WHERE u.serial = ?",
        (serial,))]
    app = create_app(AppSettings(db_path=tmp / "pages.db"), db=db)
    with TestClient(app) as c:
        c.get("/login")
        c.post("/login", data={"username": "ada", "password": "admin-pw-1",
                               "csrf_token": c.cookies.get("srt_login_csrf")})
        base, _ = _timed(c, "/login")
        print(f"baseline /login: {base * 1e3:.1f} ms")
        pages = [
            "/", "/units", "/units?serial=BK-01", "/units?outcome=FAIL&model=M1",
            "/units?date_from=2026-11-10&date_to=2026-11-12", f"/units/{serial}",
            "/runs/5000", f"/runs/{sim_run}", f"/runs/{sim_run}/sequences/s0/1/plot",
            "/runs/5000/certificate", f"/runs/{sim_run}/certificate",
            "/trends?param=kxx&serial=BK-00001", "/trends?param=lz",
            "/trends?param=arw_x&serial=BK-00001", "/trends?param=arw_x",
            f"/units/{serial}/repeatability?" + "&".join(f"run={r}" for r in unit_runs),
            "/admin/users", "/admin/profiles", "/admin/tokens", "/admin/audit",
            "/admin/outbox",
        ]
        worst = 0.0
        for path in pages:
            med, mx = _timed(c, path)
            worst = max(worst, med)
            flag = "ok" if med < PAGE_TARGET_S else "SLOW"
            print(f"{path:<48} median {med * 1e3:6.1f} ms  max {mx * 1e3:6.1f} ms  "
                  f"x{med / base:5.1f} baseline  {flag}")
        print(f"slowest page median {worst * 1e3:.1f} ms (target < {PAGE_TARGET_S * 1e3:.0f} ms)")
        # The certificate's PDF is its page laid out by WeasyPrint: timed against that page.
        page_s, _ = _timed(c, f"/runs/{sim_run}/certificate")
        pdf_s, pdf_max = _timed(c, f"/runs/{sim_run}/certificate.pdf")
        print(f"certificate PDF median {pdf_s * 1e3:.0f} ms, max {pdf_max * 1e3:.0f} ms: "
              f"x{pdf_s / page_s:.0f} its HTML page ({page_s * 1e3:.1f} ms)")
    db.close()


def bench_sse(tmp: Path) -> None:
    from playwright.sync_api import sync_playwright

    from tests.web_live import start_live_station

    db = open_database(tmp / "sse.db")
    with db.write() as conn:
        store_users.create_user(conn, "olga", "operator", "operator-pw")
    live = start_live_station(db, tmp / "sse.db")
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=[
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync"])
            page = browser.new_page()
            page.goto(live.url + "/login")
            page.fill("#username", "olga")
            page.fill("#password", "operator-pw")
            page.keyboard.press("Enter")
            page.wait_for_url(live.url + "/")
            page.fill("#serial-input", "SN-SSE-1")
            page.keyboard.press("Enter")
            page.wait_for_selector("#start:focus")
            page.keyboard.press("Enter")
            page.wait_for_selector("#tiles")
            page.evaluate("""() => { window.__lat = [];
                const es = new EventSource('/run/events');
                es.addEventListener('panel', e => { if (e.lastEventId)
                    window.__lat.push((Date.now() - Date.parse(e.lastEventId)) / 1000); });
                es.addEventListener('end', () => es.close()); }""")
            page.wait_for_selector("#result", timeout=120_000)
            lat = page.evaluate("window.__lat")
            browser.close()
    finally:
        live.close()
        db.close()
    if not lat:
        raise RuntimeError("no SSE frame carried a runner event")
    lat.sort()
    p95 = lat[int(0.95 * (len(lat) - 1))]
    print(f"SSE: {len(lat)} frames; runner event -> browser latency median "
          f"{statistics.median(lat) * 1e3:.0f} ms, p95 {p95 * 1e3:.0f} ms, max "
          f"{lat[-1] * 1e3:.0f} ms (target < {SSE_TARGET_S * 1e3:.0f} ms); "
          f"max/target x{lat[-1] / SSE_TARGET_S:.2f}")


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        bench_pages(Path(d))
        if Path(CHROMIUM).exists():
            bench_sse(Path(d))
        else:
            print("SSE latency: skipped, /usr/bin/chromium is not installed")


if __name__ == "__main__":
    main()


