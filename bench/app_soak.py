"""A soak of the web app on a network (issue 31): hours without drift, one operator, tabs closing and reopening.

Serves the app as a user would (``tissue-mppi serve --host 127.0.0.1 --token ...`` in a subprocess, its output in a
log; default: the paper-scale liver demo) and drives it from headless Chromium (Playwright): an operator tab that
takes control and starts autonomy, and ``--observers`` observer tabs in browsers of their own. Every
``--goal-every-s`` the operator types a new goal into "Goal, absolute (mm)" and presses Start autonomy if the last run
has ended: first the scenario's own goal (for ``--lead-in-s``: the demo's approach), then round a square of side
``--step-mm`` from where the target got to, back toward where it started (the approach ends near the strain limit:
a square beyond it is refused as out of reach, goal after goal), one coordinate per move. Every ``--reopen-every-s`` it
closes its tab and opens a new one in its browser, which gets control back (its browser's seat) or takes it once
the closed tab's control is free.

Recorded: the server's resident memory (/proc/PID/status VmRSS) every ``--sample-s``; every goal's outcome as the app
reports it on the status line and in its notifications (reached, refused with the reason the app gives, or not
reached when the next goal came, with the error left); how control came back after each reopen; what every observer
tab's control line said; tracebacks in the server's log and errors in the pages. A table goes to stdout at the end
(and ``--out``: JSON) with the issue's criteria, each pass or fail: resident memory growth under 5 % after the first
minute of autonomy, no exception in the server's log (nor in the pages), every goal either reached or refused with
its reason (a goal the next one overtook while autonomy still ran toward it is neither: it fails this; so does an
edit the app lost, its goal box showing another goal at the end of the goal's time), every reopened
tab back in control, every observer watching, and the soak run to its end (a server that dies, or a script error,
ends the soak early and fails it; the figures up to then are still written).

    python -m bench.app_soak --minutes 30 --out bench/results/app_soak_cpu_30min.json
    python -m bench.app_soak --minutes 4                                                # a short check
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
PAGE_TIMEOUT_MS = 600_000  # the longest any page may take to answer (a software-rendered tab on a loaded machine)
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
STATUS = re.compile(r"(autonomy|teleop|idle) · [^\n]*success: (yes|no|-)\n\s*error \(mm\): ([^\n]*)\n[^\n]*\n([^\n]*)")
GOAL_LABEL = "Goal, absolute"
# the input elements of the "Goal, absolute (mm)" vector (its label points at the first one, the others follow)
GOAL_INPUTS = """(label) => {
  const l = [...document.querySelectorAll('label')].find(x => x.innerText.trim().startsWith(label));
  if (!l) return null;
  let box = document.getElementById(l.htmlFor);
  while (box && box.querySelectorAll('input').length < 3) box = box.parentElement;
  return box ? [...box.querySelectorAll('input')].slice(0, 3).map(i => i.id || null) : null;
}"""
# a notification (or the status line) saying autonomy will not start for this goal: "Cannot start autonomy" (e.g.
# every target already within tolerance), "Goal out of reach: ... Autonomy did not start" (the reach check); a run
# that starts and then stops (the iteration limit, no progress, held at the strain limit) is "stopped", with its reason
REFUSED = re.compile(r"Cannot start|did not start|refus", re.I)
GROWTH_LIMIT_PCT = 5.0  # the criterion
# a line of the server's log that reports a fault: a traceback, an exception's line (ValueError: ..., "Exception in
# callback"), a logged ERROR, asyncio's "exception was never retrieved"; not a word in a report (the mesh's quality
# line says "volume error n/a")
FAULT = re.compile(r"Traceback|\w*(Error|Exception)\b|\bERROR\b|\bexception\b")
TARGET_POSITION = """() => { const o = window.__viserMutable && window.__viserMutable.nodeRefFromName['/targets/0'];
  return o ? [o.position.x, o.position.y, o.position.z] : null; }"""
NOTIFICATIONS = """() => [...document.querySelectorAll('.mantine-Notification-root')].map(n => n.innerText.trim())"""


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def status_of(text: str) -> dict | None:
    """The status line of a page's text: mode, success, errors (mm), message."""
    m = STATUS.search(text)
    if m is None:
        return None
    errs = [float(x) for x in m.group(3).split(",") if x.strip() not in ("", "-")]
    return {"mode": m.group(1), "success": m.group(2), "errors_mm": errs, "message": m.group(4).strip()}


class Soak:
    """The server, the browsers and the record."""

    def __init__(self, args) -> None:
        self.args = args
        self.token = secrets.token_urlsafe(24)
        self.t0 = time.monotonic()
        self.samples: list[dict] = []
        self.goals: list[dict] = []
        self.reopens: list[dict] = []
        self.observer_lines: list[dict] = []
        self.page_errors: list[str] = []
        self.console_errors: dict[str, int] = {}
        self.notes: list[dict] = []
        self._shown_notes: set[str] = set()  # the notifications on the operator's page at the last look

    def now(self) -> float:
        return time.monotonic() - self.t0

    # ------------------------------------------------------------------ server
    def start_server(self) -> None:
        a = self.args
        self.log_path = Path(a.log or tempfile.NamedTemporaryFile(prefix="app_soak_", suffix=".log", delete=False).name)
        limit_s = a.minutes * 60 + a.lead_in_s + 900  # the server ends by itself if this script dies
        cmd = [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--token", self.token,
               "--port", str(a.port or free_port()), "--device", a.device, "--duration-s", str(limit_s)]  # fmt: skip
        if a.scene:
            cmd += ["--scene", a.scene]
        if a.scenario:
            cmd += ["--scenario", a.scenario]
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        t_end = time.monotonic() + 600
        while time.monotonic() < t_end:
            m = re.search(r"open (http://\S+)", self.log_path.read_text())
            if m:
                self.url = m.group(1)
                print(f"[{self.now():6.0f} s] server pid {self.proc.pid}, {self.url}, log {self.log_path}", flush=True)
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.5)
        raise SystemExit(f"error: the server did not start:\n{self.log_path.read_text()[-3000:]}")

    def stop_server(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()

    # ------------------------------------------------------------------ pages
    def open_page(self, context, name: str):
        page = context.new_page()
        page.set_default_timeout(PAGE_TIMEOUT_MS)  # a software-rendered page on a loaded machine answers late

        def console(msg) -> None:
            if msg.type == "error":
                key = f"{name}: {msg.text[:60]}"
                self.console_errors[key] = self.console_errors.get(key, 0) + 1

        page.on("pageerror", lambda e: self.page_errors.append(f"[{self.now():.0f} s] {name}: {e}"))
        page.on("console", console)
        page.goto(self.url)
        page.wait_for_function("() => !document.body.innerText.includes('Connecting...')")
        page.wait_for_function("() => /(has|have) control/i.test(document.body.innerText)")
        return page

    def take_control(self, page) -> str:
        """Until this tab has control: "reclaimed" (its browser's seat), or "taken" (Take control once free)."""
        t_end = time.monotonic() + PAGE_TIMEOUT_MS / 1e3
        pressed = False
        while time.monotonic() < t_end:
            text = page.inner_text("body")
            if "You have control" in text:
                return "taken" if pressed else "reclaimed"
            if "Nobody has control" in text and not pressed:
                page.get_by_role("button", name="Take control").dispatch_event("click")
                pressed = True
            time.sleep(0.25)
        raise RuntimeError(f"the operator's tab did not get control within {PAGE_TIMEOUT_MS / 1e3:.0f} s")

    def target_mm(self, page) -> np.ndarray:
        """Where target 1 is now (mm, scene frame), from the page's scene."""
        p = page.evaluate(TARGET_POSITION)
        if p is None:
            raise RuntimeError("the page shows no target (the soak needs a scenario with one)")
        return np.asarray(p, float) * 1e3

    def goal_inputs(self, page) -> list:
        ids = page.evaluate(GOAL_INPUTS, GOAL_LABEL)
        if not ids or None in ids:
            raise RuntimeError("the 'Goal, absolute (mm)' inputs are not on the page")
        return [page.locator(f'[id="{i}"]') if i else None for i in ids]

    def read_goal(self, page) -> np.ndarray:
        return np.array([float(x.input_value()) for x in self.goal_inputs(page)])

    def set_goal(self, page, goal_mm: np.ndarray, current_mm: np.ndarray) -> None:
        for axis, box in enumerate(self.goal_inputs(page)):
            if abs(goal_mm[axis] - current_mm[axis]) > 1e-6:
                box.fill(f"{goal_mm[axis]:.2f}")

    def poll_notes(self, page) -> list[str]:
        """Notifications now on the operator's page that were not there at the last look (each kept with its time).
        The same text shown again later (the same refusal for another goal, after the first closed) is new again."""
        shown = page.evaluate(NOTIFICATIONS)
        fresh = [text for text in dict.fromkeys(shown) if text not in self._shown_notes]
        self._shown_notes = set(shown)
        for text in fresh:
            self.notes.append({"t_s": round(self.now(), 1), "text": " ".join(text.split())})
        return fresh

    # ------------------------------------------------------------------ one goal
    def run_goal(self, page, goal_mm: np.ndarray, seconds: float, label: str) -> None:
        """Set ``goal_mm`` (unless it is already the goal), start autonomy if it is not running, and watch the status
        line and the notifications for ``seconds``: the goal's outcome as the app reports it."""
        current = self.read_goal(page)
        self.set_goal(page, goal_mm, current)
        t_set = self.now()
        rec = {"goal": label, "goal_mm": [round(float(x), 2) for x in goal_mm], "t_set_s": round(t_set, 1),
               "outcome": None, "after_s": None, "reason": "", "notes": [], "error_mm_at_set": None,
               "error_mm_min": None}  # fmt: skip
        running_seen = pressed = False
        last = None
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.check_server()
            st = status_of(page.inner_text("body"))
            for note in self.poll_notes(page):
                rec["notes"].append(" ".join(note.split()))
                if rec["outcome"] is None and REFUSED.search(note):  # autonomy did not start, and says why
                    rec.update(outcome="refused", after_s=round(self.now() - t_set, 1), reason=" ".join(note.split()))
            if st is not None:
                last = st
                err = max(st["errors_mm"]) if st["errors_mm"] else None
                if err is not None:
                    rec["error_mm_at_set"] = err if rec["error_mm_at_set"] is None else rec["error_mm_at_set"]
                    rec["error_mm_min"] = err if rec["error_mm_min"] is None else min(rec["error_mm_min"], err)
                if st["mode"] == "autonomy":
                    running_seen = True
                elif st["mode"] == "idle" and rec["outcome"] is None:
                    if running_seen:  # the run toward this goal ended: how, the status line says
                        ok = st["success"] == "yes"
                        how = "reached" if ok else "refused" if REFUSED.search(st["message"]) else "stopped"
                        rec.update(outcome=how, after_s=round(self.now() - t_set, 1), reason=st["message"])
                    elif not pressed:
                        page.get_by_role("button", name="Start autonomy").dispatch_event("click")
                        pressed = True
            time.sleep(0.4)
        if rec["outcome"] is None:
            errs = last["errors_mm"] if last else []
            rec.update(outcome="not reached", after_s=round(self.now() - t_set, 1),
                       reason=f"next goal came: mode {last['mode'] if last else '?'}, error {errs} mm")  # fmt: skip
        # the goal the app has now (its box shows the session's goal): an edit it lost makes "reached" (or "already
        # within tolerance") about another goal
        app_goal = self.read_goal(page)
        rec["app_goal_mm"] = [round(float(x), 2) for x in app_goal]
        if np.abs(app_goal - goal_mm).max() > 0.05:
            rec.update(app_outcome=rec["outcome"], outcome="edit lost",
                       reason=f"the app's goal is {rec['app_goal_mm']} mm, not the one typed; the app said: "
                              f"{rec['outcome']}: {rec['reason']}")  # fmt: skip
        self.goals.append(rec)
        print(f"[{self.now():6.0f} s] goal {label} {rec['goal_mm']} mm: {rec['outcome']} after {rec['after_s']} s, "
              f"error {rec['error_mm_at_set']} -> smallest {rec['error_mm_min']} mm ({rec['reason'][:100]})",
              flush=True)  # fmt: skip

    # ------------------------------------------------------------------ samples
    def sample(self) -> None:
        """The server's resident memory every ``--sample-s`` on a thread of its own (a slow page delays nothing)."""
        while not self._stop.wait(self.args.sample_s):
            if self.proc.poll() is not None:
                return
            self.samples.append({"t_s": round(self.now(), 1), "rss_mib": round(rss_mib(self.proc.pid), 1)})

    def check_server(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"the server exited (status {self.proc.returncode}) at {self.now():.0f} s")

    def check_observers(self, observers, op) -> None:
        """Each observer's control line, and its status line beside the operator's (they show the same session)."""
        mine = status_of(op.inner_text("body"))
        for i, page in enumerate(observers):
            t_end = time.monotonic() + 30.0  # an observer tab may show the hand-over a moment later
            text = page.inner_text("body")
            while "has control: you are watching" not in text and time.monotonic() < t_end:
                time.sleep(0.5)
                text = page.inner_text("body")
            line = next((x for x in text.splitlines() if "has control" in x), "")
            st = status_of(text)
            self.observer_lines.append({"t_s": round(self.now(), 1), "observer": i + 1, "line": line.strip(),
                                        "status": st and [st["mode"], st["errors_mm"]],
                                        "operator_status": mine and [mine["mode"], mine["errors_mm"]]})  # fmt: skip

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        from playwright.sync_api import sync_playwright

        a = self.args
        self.aborted, t_soak0 = None, None
        self.start_server()
        self._stop = threading.Event()
        threading.Thread(target=self.sample, daemon=True).start()
        pw = sync_playwright().start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            # small windows: each tab renders the liver in software (SwiftShader) on the machine's CPU
            op_context = browser.new_context(viewport={"width": 960, "height": 640})
            ob_contexts = [browser.new_context(viewport={"width": 480, "height": 360}) for _ in range(a.observers)]
            op = self.open_page(op_context, "operator")
            self.reopens.append({"t_s": round(self.now(), 1), "how": self.take_control(op), "reopened": False})
            observers = [self.open_page(c, f"observer {i + 1}") for i, c in enumerate(ob_contexts)]
            g0 = self.read_goal(op)  # the scenario's goal (mm)
            rest = self.target_mm(op)  # where the target starts
            self.run_goal(op, g0, a.lead_in_s, "scenario")
            # then round a square from where the target got to, back toward where it started (in the two coordinates
            # the approach moved most): each move changes one coordinate of the goal, each corner is within
            # step * sqrt(2) of a point the target reached, and none stretches the tissue further than the approach
            base = np.round(self.target_mm(op), 1)
            moved = base - rest
            i, j = sorted(np.argsort(-np.abs(moved))[:2])
            u, v = np.zeros(3), np.zeros(3)
            u[j], v[i] = -np.sign(moved[j]) * a.step_mm, -np.sign(moved[i]) * a.step_mm
            square = [base + u, base + u + v, base + v, base]
            t_soak0 = self.now()
            last_reopen = self.now()
            k = 0
            while self.now() - t_soak0 < a.minutes * 60:
                self.check_server()
                if self.now() - last_reopen >= a.reopen_every_s:
                    op.close()
                    t = self.now()
                    op = self.open_page(op_context, "operator")
                    loaded = self.now() - t
                    how = self.take_control(op)
                    self.reopens.append({"t_s": round(t, 1), "how": how, "reopened": True, "page_s": round(loaded, 1),
                                         "control_after_s": round(self.now() - t, 1)})  # fmt: skip
                    print(f"[{self.now():6.0f} s] operator tab reopened: control {how} after "
                          f"{self.now() - t:.1f} s", flush=True)  # fmt: skip
                    last_reopen = self.now()
                    self.check_observers(observers, op)
                self.run_goal(op, square[k % 4], a.goal_every_s, f"square {k % 4 + 1}")
                k += 1
            self.check_observers(observers, op)
        except Exception as e:  # the soak ends early: what it recorded is still reported (and fails the criteria)
            import traceback

            traceback.print_exc()
            self.aborted = f"{type(e).__name__}: {e}"
            print(f"[{self.now():6.0f} s] the soak ended early: {self.aborted}", flush=True)
        finally:
            self.soak_s = self.now() - t_soak0 if t_soak0 is not None else 0.0
            self._stop.set()
            browser.close()
            pw.stop()
            self.stop_server()
        return self.report()

    # ------------------------------------------------------------------ the record
    def report(self) -> dict:
        log = self.log_path.read_text(errors="replace")
        tracebacks = log.count("Traceback (most recent call last)")
        exc_lines = [line for line in log.splitlines() if FAULT.search(line)]
        other_lines = [line for line in log.splitlines() if not line.startswith("tissue-mppi: ")]
        rss = np.array([s["rss_mib"] for s in self.samples])
        t = np.array([s["t_s"] for s in self.samples])
        # "after the first minute": of autonomy (the controller is built when the first run starts: a step, not drift)
        start = self.goals[0]["t_set_s"] if self.goals else (t[0] if len(t) else 0.0)
        after = rss[t >= start + 60] if len(rss) else rss
        base = float(after[0]) if len(after) else float("nan")
        counts: dict[str, int] = {}
        for g in self.goals:
            counts[g["outcome"]] = counts.get(g["outcome"], 0) + 1
        growth = round(100.0 * (float(after.max()) - base) / base, 2) if len(after) else None
        a = self.args
        reopened = len([x for x in self.reopens if x["reopened"]])
        watching = [x for x in self.observer_lines if "has control: you are watching" in x["line"]]
        unexplained = [g for g in self.goals if g["outcome"] != "reached" and not g["reason"].strip()]
        criteria = {
            "ran to the end": (self.aborted is None and self.soak_s >= a.minutes * 60,
                               f"{self.soak_s / 60:.1f} of {a.minutes:g} min" + (f"; ended: {self.aborted}"
                                                                                  if self.aborted else "")),
            f"memory growth under {GROWTH_LIMIT_PCT:g} % after the first minute": (
                growth is not None and growth < GROWTH_LIMIT_PCT, f"{growth} %"),
            "no exception in the server's log or the pages": (
                tracebacks == 0 and not exc_lines and not self.page_errors,
                f"{tracebacks} tracebacks, {len(exc_lines)} error lines, {len(self.page_errors)} page errors"),
            "every goal reached or refused with its reason": (
                bool(self.goals) and set(counts) <= {"reached", "refused"} and not unexplained,
                ", ".join(f"{n} {k}" for k, n in counts.items())),
            # (a reopened tab that does not get control ends the soak: take_control raises)
            "every reopened tab back in control": (reopened > 0 or self.soak_s < a.reopen_every_s,
                                                   f"{reopened} reopens"),
            "every observer watching": (
                bool(self.observer_lines) and len(watching) == len(self.observer_lines),
                f"{len(watching)} of {len(self.observer_lines)} observer lines"),
        }  # fmt: skip
        return {
            "passed": all(ok for ok, _ in criteria.values()),
            "criteria": {k: {"pass": bool(ok), "figure": fig} for k, (ok, fig) in criteria.items()},
            "aborted": self.aborted,
            "soak_s": round(self.soak_s, 1),
            "minutes": self.args.minutes,
            "goal_every_s": self.args.goal_every_s,
            "reopen_every_s": self.args.reopen_every_s,
            "observers": self.args.observers,
            "device": self.args.device,
            "rss_first_mib": float(rss[0]) if len(rss) else None,
            "autonomy_from_s": start,
            "rss_after_1min_mib": base,
            "rss_last_mib": float(rss[-1]) if len(rss) else None,
            "rss_max_mib": float(rss.max()) if len(rss) else None,
            "rss_growth_after_1min_pct": growth,
            "tracebacks_in_log": tracebacks,
            "exception_lines": exc_lines[:20],
            "other_log_lines": other_lines[:50],
            "goal_outcomes": counts,
            "goals": self.goals,
            "reopens": self.reopens,
            "observer_lines": self.observer_lines,
            "notifications": self.notes,
            "page_errors": self.page_errors,
            "console_errors": self.console_errors,
            "samples": self.samples,
            "log": str(self.log_path),
            "load_average": os.getloadavg(),
        }


def print_table(r: dict) -> None:
    print(f"\n## app soak: {r['minutes']:g} min after the lead-in, goal every {r['goal_every_s']:g} s, operator tab "
          f"reopened every {r['reopen_every_s']:g} s, {r['observers']} observers, device {r['device']}\n")  # fmt: skip
    print("| resident memory (MiB) | first | 1 min into autonomy | last | max | growth after that minute |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| server | {r['rss_first_mib']} | {r['rss_after_1min_mib']} | {r['rss_last_mib']} | {r['rss_max_mib']} | "
          f"{r['rss_growth_after_1min_pct']} % |\n")  # fmt: skip
    print(f"tracebacks in the server's log: {r['tracebacks_in_log']}; page errors: {len(r['page_errors'])}; "
          f"console errors: {sum(r['console_errors'].values())}")  # fmt: skip
    print(f"goals: {r['goal_outcomes']}")
    reasons: dict[str, int] = {}
    for g in r["goals"]:
        if g["outcome"] != "reached":
            key = f"{g['outcome']}: {re.sub(r'[0-9.]+', 'N', g['reason'])[:120]}"
            reasons[key] = reasons.get(key, 0) + 1
    for key, n in reasons.items():
        print(f"  {n} x {key}")
    how: dict[str, int] = {}
    for x in r["reopens"]:
        if x["reopened"]:
            how[x["how"]] = how.get(x["how"], 0) + 1
    after = [x["control_after_s"] for x in r["reopens"] if x["reopened"]]
    page = [x["page_s"] for x in r["reopens"] if x["reopened"]]
    print(f"operator tab reopened {len(after)} times: control {how}" +
          (f", back {min(after):.1f}-{max(after):.1f} s after the close (the page itself took "
           f"{min(page):.1f}-{max(page):.1f} s to connect)" if after else ""))  # fmt: skip
    lines = {re.sub(r"\d+", "N", x["line"]) for x in r["observer_lines"]}
    print(f"observers' control line: {sorted(lines)}")
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in r['load_average'])}\n")
    print("| criterion | figure | |\n| --- | --- | --- |")
    for name, c in r["criteria"].items():
        print(f"| {name} | {c['figure']} | {'pass' if c['pass'] else '**FAIL**'} |")
    verdict = "PASS: the soak meets every criterion" if r["passed"] else "FAIL: the soak does not meet every criterion"
    print(f"\n{verdict}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[1:]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--minutes", type=float, default=30.0, help="length of the soak after the lead-in")
    ap.add_argument("--lead-in-s", type=float, default=60.0, help="this long for the scenario's own goal")
    ap.add_argument("--goal-every-s", type=float, default=10.0, help="a new goal this often")
    ap.add_argument("--reopen-every-s", type=float, default=60.0, help="the operator's tab is closed and reopened")
    ap.add_argument("--observers", type=int, default=2, help="observer tabs, each in a browser of its own")
    ap.add_argument("--step-mm", type=float, default=6.0, help="side of the square the goal goes round (mm)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="resident memory sampled this often")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scene", default=None, help="a scene instead of the paper-scale demo (needs a target)")
    ap.add_argument("--scenario", default=None, help="a scenario TOML instead of the demo")
    ap.add_argument("--port", type=int, default=None)
    ap.add_argument("--log", default=None, help="the server's log (default: a temporary file)")
    ap.add_argument("--out", type=Path, default=None, help="JSON of everything recorded")
    args = ap.parse_args()
    result = Soak(args).run()
    print_table(result)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    sys.exit(0 if result["passed"] else 1)


if __name__ == "__main__":
    main()
