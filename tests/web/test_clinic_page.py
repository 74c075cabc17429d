"""The clinic page as a clinician sees it (issue 19), in headless Chromium at 1366×768 and
1920×1080, against a real ``hipexo serve`` (simulated exoskeleton).

One walk through a visit: the page opened the way the server prints it (``/?token=``),
E-STOP and the status line in view after every panel is scrolled to its end, a new
subject, the confirmation an assisted trial asks for on a visit not zeroed, the bring-up
results kept, a speed outside the clinic's limits refused (never clamped), a transparent
then an assisted trial (the live plots hold the second trial's data only, from its start),
a second tab, the E-STOP latched (the status never says "running" beside it), History and
Progress with the trials' kinds, Review windowed, and a changed subject code clearing the
page. A screenshot of every step is kept in ``out/screenshots/`` (git-ignored).

It also holds what the older walk (``test_dashboard.py``, merged here so the suite starts
one server and one browser instead of two) checked: refused codes read as sentences, Close
visit refused while a trial runs, Export visit as a browser download (its zip read back),
Close visit, and the same code resuming with History listing the earlier visit. Persistence
across a server restart is ``tests/app/test_server_walkthrough.py``'s, a reconnecting tab
``tests/app/test_restart.py``'s.

E-STOP must never be covered: besides its box inside the viewport, the walk asserts it is
the topmost element at its centre (``document.elementFromPoint``) at open, after a reload,
beside a download's notice and while latched, at both sizes, with viser's own notices (the
"software WebGL rendering" one a PC without GPU acceleration shows) left open.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.recording.recorder import read_recording
from tests.app.conftest import TOKEN, Server, wait_until

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
REPO_ROOT = Path(__file__).resolve().parents[2]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin"),
]
if CHROMIUM.exists():
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import Locator, Page, sync_playwright

SIZES = ((1366, 768), (1920, 1080))
#: Faults of a trial whose loop the host starved (not the page's matter; see retried()).
HOST_LOAD_FAULTS = ("motor_silent", "motor_not_enabled", "controller_stall", "controller_hung")
SHOTS = REPO_ROOT / "out" / "screenshots"

#: Scroll every scrollable element of the page to its end (what a clinician does to reach
#: History or Loop health); returns how many were scrolled.
SCROLL_ALL = """() => {
  let n = 0;
  for (const el of document.querySelectorAll('*')) {
    const st = getComputedStyle(el);
    if (/(auto|scroll)/.test(st.overflowY) && el.scrollHeight > el.clientHeight + 2) {
      el.scrollTop = el.scrollHeight; n += 1;
    }
  }
  return n;
}"""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    data = tmp_path / "data"
    data.mkdir()
    srv = Server(data, f"sqlite:///{tmp_path / 'hipexo.db'}")
    srv.start(timeout_s=240)  # a loaded 2-core machine loads the models slowly
    try:
        yield srv
    finally:
        srv.stop()


def dashboard_url(server: Server) -> str:
    """The address ``hipexo serve`` printed for its dashboard (the port it really bound),
    without the ``?token=`` it prints it with."""
    found = re.findall(r"dashboard: (http://\S+)", (server.data_dir / "server.log").read_text())
    assert found, "the server did not print its dashboard URL"
    assert "?token=" in found[-1], "the start line gives the dashboard's address with its token"
    return str(found[-1]).split("?", 1)[0].rstrip("/")


def input_in_row(page: Page, label: str) -> Locator:
    """viser does not nest inputs in their labels: find the input through the label's row."""
    row = page.locator("div", has=page.get_by_text(label, exact=True)).filter(
        has=page.locator("input")
    )
    return row.last.locator("input").first


def button(page: Page, label: str) -> Locator:
    return page.get_by_role("button", name=label, exact=True)


#: What is drawn on top at the centre of the E-STOP button: the button's own label if
#: nothing covers it, else what covers it (a notice, another panel).
TOP_AT = """([x, y]) => {
  const el = document.elementFromPoint(x, y);
  if (!el) return null;
  const b = el.closest('button');
  return b ? b.innerText.trim() : (el.className || el.tagName).toString().slice(0, 120);
}"""


def _estop_on_top(page: Page) -> None:
    """E-STOP is the topmost element at its centre: no notice or panel covers it."""
    estop = button(page, "E-STOP").or_(button(page, "E-STOP LATCHED"))
    box = estop.bounding_box()
    assert box is not None
    top = page.evaluate(TOP_AT, [box["x"] + box["width"] / 2, box["y"] + box["height"] / 2])
    assert top in ("E-STOP", "E-STOP LATCHED"), f"E-STOP is covered by {top!r}"


def _open(page: Page, url: str) -> None:
    """Load the page the way the server prints it; viser's notices are left open (a
    clinician may never close them) and must not cover E-STOP."""
    page.goto(f"{url}/?token={TOKEN}")
    wait_until("the page", lambda: button(page, "E-STOP").count() == 1, timeout_s=120)
    time.sleep(1.0)  # viser's browser checks show their notices just after the first render
    _estop_on_top(page)


def _text(page: Page, pattern: str, timeout_s: float = 30.0) -> str:
    rx = re.compile(pattern)

    def found() -> str | None:
        body = page.inner_text("body")
        m = rx.search(body)
        return m.group(0) if m else None

    return str(wait_until(f"text /{pattern}/", found, timeout_s))


def _status(page: Page) -> str:
    """The status line alone (the panel's message follows it in the same element)."""
    shown = str(page.get_by_text(re.compile(r"^Subject .* · Visit ")).first.inner_text())
    return shown.splitlines()[0]


def _estop_in_view(page: Page) -> dict[str, Any]:
    """After scrolling every panel to its end: E-STOP, Clear E-STOP and the status line
    lie inside the viewport."""
    page.evaluate(SCROLL_ALL)
    time.sleep(0.3)
    vp = page.viewport_size
    assert vp is not None
    boxes = {}
    for name, loc in (
        ("estop", button(page, "E-STOP").or_(button(page, "E-STOP LATCHED"))),
        ("clear", button(page, "Clear E-STOP")),
        ("status", page.get_by_text(re.compile(r"^Subject .* · Visit ")).first),
    ):
        box = loc.bounding_box()
        assert box is not None, name
        assert box["x"] >= 0 and box["x"] + box["width"] <= vp["width"], (name, box, vp)
        assert box["y"] >= 0 and box["y"] + box["height"] <= vp["height"], (name, box, vp)
        boxes[name] = box
    _estop_on_top(page)
    return boxes


class _BrowserBelowTheLoop:
    """Keeps every thread of this test's Chromium at nice 10 while the walk runs.

    The loop asks for real-time priority, which this machine refuses (it runs at nice 0),
    and Chromium run as root raises its own GPU process (software WebGL) to nice -8: a
    page load then stalled the loop past [control] stall_fault_s and faulted the trial
    mid-walk. On a clinic PC the browser runs as a user (never below nice 0) and the loop
    at real-time priority; this puts the test's browser below the loop in the same way.
    Threads, not processes: Linux's nice is per thread, and Chromium sets it per thread.
    """

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="renice-chromium", daemon=True)

    def __enter__(self) -> _BrowserBelowTheLoop:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.wait(0.5):
            parents: dict[int, int] = {}
            names: dict[int, str] = {}
            for d in Path("/proc").iterdir():
                if d.name.isdigit():
                    with contextlib.suppress(OSError, ValueError, IndexError):
                        stat = (d / "stat").read_text()
                        names[int(d.name)] = stat[stat.index("(") + 1 : stat.rindex(")")]
                        parents[int(d.name)] = int(stat[stat.rindex(")") + 2 :].split()[1])
            for pid, name in names.items():
                if "chrom" not in name:
                    continue
                up, seen = parents.get(pid, 0), 0
                while up not in (0, 1, me) and seen < 32:
                    up, seen = parents.get(up, 0), seen + 1
                if up != me:
                    continue
                with contextlib.suppress(OSError):
                    for task in Path(f"/proc/{pid}/task").iterdir():
                        tid = int(task.name)
                        if os.getpriority(os.PRIO_PROCESS, tid) < 10:
                            os.setpriority(os.PRIO_PROCESS, tid, 10)


def _set(page: Page, label: str, value: str) -> None:
    field = input_in_row(page, label)
    field.fill(value)
    field.press("Enter")


@pytest.mark.timeout(900)
def test_a_visit_as_a_clinician_sees_it(server: Server, tmp_path: Path) -> None:
    api = server.client()
    url = dashboard_url(server)
    code = f"N{int(time.time()) % 100000:05d}"
    # Kept as they are taken, so a failing run still shows how far the page got.
    shots = SHOTS
    shots.mkdir(parents=True, exist_ok=True)
    for old in shots.glob("p[0-9][0-9]-*.png"):
        old.unlink()

    def running() -> int | None:
        trial = api.get("/api/status").json().get("trial")
        return int(trial["id"]) if trial else None

    with _BrowserBelowTheLoop(), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        # One page, resized between the two screens (a second page load costs a minute on
        # a loaded 2-core machine with software WebGL).
        page = browser.new_page(viewport={"width": 1366, "height": 768}, accept_downloads=True)
        page.set_default_timeout(120_000)  # a loaded machine, software WebGL
        n = 0

        def sizes() -> Iterator[None]:
            for w, h in SIZES:
                page.set_viewport_size({"width": w, "height": h})
                time.sleep(0.5)
                yield
            page.set_viewport_size({"width": 1366, "height": 768})

        def shot(page: Page, name: str) -> None:
            nonlocal n
            n += 1
            vp = page.viewport_size or {"width": 0, "height": 0}
            path = shots / f"p{n:02d}-{name}-{vp['width']}x{vp['height']}.png"
            # Software WebGL on a loaded machine can take long to paint: be patient.
            page.screenshot(path=str(path), timeout=180_000, animations="disabled")

        # --- open: tab title, E-STOP pinned and uncovered at both sizes ------------------
        _open(page, url)
        assert page.title() == "hipexo"
        for _ in sizes():
            boxes = _estop_in_view(page)
            assert boxes["estop"]["y"] < 120
            shot(page, "open-scrolled")
        assert button(page, "Export visit").is_disabled()
        assert button(page, "Start trial").is_disabled()  # no session yet
        assert button(page, "Stop trial").is_disabled()

        # --- refused codes read as sentences about the code ------------------------------
        button(page, "Start session").click()
        text = _text(page, r"Enter the subject's pseudonymous code first")
        _set(page, "Subject code", "Jane Doe!")
        button(page, "Start session").click()
        text = _text(page, r"'Jane Doe!' is not a valid subject code[^\n]*")
        assert "letters, digits" in text and "Error" not in text, text
        assert not [s for s in api.get("/api/subjects").json() if s["code"] == "Jane Doe!"]
        shot(page, "invalid-code-refused")

        # --- a new subject ---------------------------------------------------------------
        _set(page, "Subject code", code)
        button(page, "Start session").click()
        _text(page, rf"New subject {code}: visit 1 started")
        assert "(new subject)" in _status(page) and "Visit 1" in _status(page)
        assert "resumed" not in page.inner_text("body")
        assert button(page, "Export visit").is_disabled()  # no finished trial yet
        shot(page, "new-subject")

        # --- an assisted trial on a visit not zeroed asks first --------------------------
        wait_until("Start trial", lambda: button(page, "Start trial").is_enabled())
        button(page, "Start trial").click()
        _text(page, r"This visit has not been zeroed, so the assisted trial would use zero")
        assert running() is None
        shot(page, "asks-before-assisting-unzeroed")

        # --- bring-up: zero and both direction checks stay listed ------------------------
        wait_until("Zero", lambda: button(page, "Zero (patient standing)").is_enabled())
        button(page, "Zero (patient standing)").click()
        _text(page, r"Zero: left [+-][\d.]+°, right [+-][\d.]+°", 90)
        for side in ("left", "right"):
            check = button(page, f"Direction check, {side}")
            wait_until("idle", check.is_enabled, 90)
            check.click()
            _text(page, rf"Direction check, {side} \(\d{{4}}-", 90)
        body = page.inner_text("body")
        assert re.search(r"Zero: left", body) and re.search(r"Direction check, left \(", body)
        shot(page, "bringup-kept")

        # --- outside the clinic's limits: refused with the limit, not clamped ------------
        assert "speed 0.2–1.4 m/s" in page.inner_text("body")  # the inputs show the limits
        _set(page, "Speed (m/s)", "5")
        wait_until("Start trial", lambda: button(page, "Start trial").is_enabled(), 60)
        button(page, "Start trial").click()
        _text(page, r"Speed 5 m/s is outside the clinic's limit for level ground \(0.2–1.4")
        assert input_in_row(page, "Speed (m/s)").input_value() == "5"
        assert running() is None
        shot(page, "limit-refused")

        # A trial the loaded host faulted (the loop starved: motor_silent, controller_stall,
        # ... on these shared 2 cores) is the loop's matter, not the page's: the step is
        # run again, at most twice, and said so in the output.
        cur: dict[str, int] = {}

        def retried(what: str, step: Callable[[], int]) -> int:
            for attempt in range(3):
                cur.pop("id", None)
                try:
                    return step()
                except (AssertionError, PlaywrightError) as exc:
                    tid = cur.get("id")
                    row = api.get(f"/api/trials/{tid}").json() if tid else {}
                    fault = str(row.get("fault") or "")
                    if (
                        attempt == 2
                        or row.get("state") != "faulted"
                        or not fault.startswith(HOST_LOAD_FAULTS)
                    ):
                        raise
                    print(f"{what}: trial {tid} faulted by the loaded host ({fault}); again")
                    cur["last"] = int(tid or 0)
                    if button(page, "Clear E-STOP").is_enabled():
                        button(page, "Clear E-STOP").click()
                    wait_until("Start trial", lambda: button(page, "Start trial").is_enabled())
                    del exc
            raise AssertionError("unreachable")

        # --- trial 1: transparent ---------------------------------------------------------
        _set(page, "Speed (m/s)", "1")
        input_in_row(page, "Assist").click()  # off: transparent

        def transparent_trial() -> int:
            button(page, "Start trial").click()
            tid = cur["id"] = int(wait_until("trial 1 running", running, 90))
            wait_until("Stop trial enabled", lambda: button(page, "Stop trial").is_enabled())
            _text(page, rf"Live plots: trial {tid} \(transparent\): running · t = ")
            time.sleep(6.0)
            shot(page, "transparent-running")
            button(page, "Stop trial").click()
            _text(page, rf"Trial {tid} \(transparent\): completed", 60)
            _text(page, rf"Live plots: trial {tid} \(transparent\): completed")
            shot(page, "between-trials")
            return tid

        first = retried("the transparent trial", transparent_trial)

        # --- trial 2: assisted; the plots hold its data only ------------------------------
        input_in_row(page, "Assist").click()  # on again
        wait_until("Start trial", lambda: button(page, "Start trial").is_enabled(), 60)

        def assisted_trial() -> int:
            before = max(first, cur.get("last", 0))
            button(page, "Start trial").click()
            tid = cur["id"] = int(
                wait_until("trial 2 running", lambda: (running() or 0) > before and running(), 90)
            )
            wait_until("Stop trial enabled", lambda: button(page, "Stop trial").is_enabled())
            title = _text(
                page, rf"Live plots: trial {tid} \(assisted\): running · t = [\d.]+–[\d.]+ s"
            )
            t_lo, t_hi = (float(v) for v in re.findall(r"[\d.]+(?= s|–)", title.split("t = ")[1]))
            elapsed = float(api.get("/api/status").json()["trial"]["elapsed_s"])
            assert t_lo < 1.0 and t_hi <= elapsed + 1.0, (title, elapsed)  # from its start on
            # Close visit while it runs: refused with a sentence, the visit stays open.
            button(page, "Close visit").click()
            _text(page, rf"Trial {tid} is still running: stop it before closing the visit")
            visit = api.get(f"/api/trials/{tid}").json()["session_id"]
            assert api.get(f"/api/sessions/{visit}").json()["closed_at"] is None
            shot(page, "assisted-running-close-refused")
            # A fresh load (as a second tab) shows the running trial's data only, and
            # viser's notices that come with a load do not cover E-STOP.
            _open(page, url)
            title2 = _text(page, rf"Live plots: trial {tid} \(assisted\): running · t = ")
            assert f"trial {first}" not in title2
            shot(page, "reloaded-same-trial")

            # --- E-STOP: latched, and the status says so and nothing else -----------------
            assert running() == tid  # (else the host faulted it: run again)
            button(page, "E-STOP").click()
            wait_until("latched", lambda: button(page, "E-STOP LATCHED").count() == 1, 10)
            for _ in range(8):  # while the trial is ending, never "running" beside the latch
                status = _status(page)
                assert "running" not in status and "E-STOP latched" in status, status
                assert button(page, "Stop trial").is_disabled()
                time.sleep(0.2)
            _text(page, r"E-STOP LATCHED — torque is zero")
            wait_until(
                "aborted", lambda: api.get(f"/api/trials/{tid}").json()["state"] != "running", 60
            )
            assert api.get(f"/api/trials/{tid}").json()["state"] == "aborted"
            shot(page, "estop-latched")
            return tid

        second = retried("the assisted trial", assisted_trial)
        visit1 = api.get(f"/api/trials/{second}").json()["session_id"]
        for _ in sizes():
            _estop_in_view(page)
            shot(page, "estop-latched-scrolled")
        assert not any(ord(ch) >= 0x2600 for ch in page.inner_text("body"))  # no emoji
        wait_until("Clear", lambda: button(page, "Clear E-STOP").is_enabled(), 60)
        button(page, "Clear E-STOP").click()
        _text(page, r"E-STOP cleared")
        wait_until("unlatched", lambda: button(page, "E-STOP").count() == 1, 10)

        # --- History and Progress: kinds beside states; aborted/transparent listed --------
        page.get_by_role("tab", name="History").click()
        listed = _text(page, r"Progress:\*?\*? ?no completed assisted trial yet \(listed, not "
                             r"plotted: [^)]*\)[^)]*\)\)")  # fmt: skip
        assert f"{first} (transparent)" in listed and f"{second} (aborted)" in listed, listed
        rows = {
            int(r.locator("td").first.inner_text()): r.inner_text()
            for r in page.locator("tr").filter(has=page.locator("td")).all()
        }
        assert "transparent" in rows[first] and "completed" in rows[first], rows
        assert "assisted" in rows[second] and "aborted" in rows[second], rows
        subject = next(s for s in api.get("/api/subjects").json() if s["code"] == code)
        hist = api.get(f"/api/subjects/{subject['id']}/history")
        trials = {t["id"]: t for v in hist.json() for t in v["trials"]}
        assert (trials[first]["kind"], trials[second]["kind"]) == ("transparent", "assisted")
        assert trials[first]["label_phase_rmse_pct"] is not None  # a clinic's measure
        # the same walking time in History as in the trial line
        walk = f"{trials[first]['duration_s']:.1f}"
        assert walk in rows[first], (walk, rows[first])
        assert not button(page, "Export visit").is_disabled()
        for _ in sizes():
            shot(page, "history")

        # --- Export visit: the zip arrives through the browser ---------------------------
        with page.expect_download(timeout=120_000) as dl:
            button(page, "Export visit").click()
        _estop_on_top(page)  # viser shows the download in a notice: not over E-STOP
        saved = tmp_path / dl.value.suggested_filename
        dl.value.save_as(saved)
        with zipfile.ZipFile(saved) as zf:
            names = set(zf.namelist())
            assert "session.json" in names and "foxglove-layout.json" in names, names
            meta = json.loads(zf.read("session.json"))
            kinds = {t["id"]: t["kind"] for t in meta["trials"]}
            assert (kinds[first], kinds[second]) == ("transparent", "assisted"), meta["trials"]
            mcaps = sorted(m for m in names if m.endswith(".mcap"))
            assert len(mcaps) >= 2, names
            for name in mcaps:
                out = tmp_path / Path(name).name
                out.write_bytes(zf.read(name))
                assert "/torque/command" in read_recording(out), name  # a finished MCAP
        _text(page, r"Visit exported: \S+_visit\d+\.zip")
        shot(page, "exported")

        # --- Review, windowed -------------------------------------------------------------
        choice = input_in_row(page, "Finished trial")
        choice.click()
        page.get_by_role("option", name=re.compile(rf"^Trial {first} — ")).click()
        button(page, "Review trial").click()
        _text(page, rf"Review of trial {first} is in the Review tab")
        page.get_by_role("tab", name="Review").click()
        _text(page, rf"Trial {first}\*?\*? \(transparent, completed\) — LG at 1 m/s, walking "
              rf"time {walk} s")  # fmt: skip
        shot(page, "review")

        # --- Close visit ------------------------------------------------------------------
        button(page, "Close visit").click()
        _text(page, r"Visit 1 closed")
        assert api.get(f"/api/sessions/{visit1}").json()["closed_at"] is not None
        wait_until("Start trial disabled", lambda: button(page, "Start trial").is_disabled())
        assert "Visit none open" in _status(page)
        shot(page, "visit-closed")

        # --- another subject's code clears the page ---------------------------------------
        _set(page, "Subject code", "OTHER-1")
        _text(page, rf"Subject changed from {code} to OTHER-1: nothing of {code} is shown")
        status = _status(page)
        assert code not in status and "Visit none open" in status, status
        assert "Live plots: trial" not in page.inner_text("body")
        shot(page, "subject-changed")

        # --- the first code again: its next visit, History lists the first ---------------
        _set(page, "Subject code", code)
        button(page, "Start session").click()
        _text(page, rf"Visit 2 started for {code} \(resumed\); \d+ bins restored")
        assert "Visit 2" in _status(page) and "(new subject)" not in _status(page)
        page.get_by_role("tab", name="History").click()
        _text(page, r"Visit 1\*?\*? — [^\n]*closed")
        for t in (first, second):
            row = page.locator("tr").filter(
                has=page.locator("td:first-child", has_text=re.compile(rf"^{t}$"))
            )
            assert row.count() == 1, t
        shot(page, "resumed-history")
        browser.close()
