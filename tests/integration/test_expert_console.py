"""The web console in real headless Chromium during a real OOD rollout: every service on loopback
(multicast scouting off), the expert gateway answering through ``--expert web``, and a person's
part played by Playwright in two browser contexts (each its own cookies, as two browsers).

The first browser sees the question with its images, completes a template from the suggestions
(templates, then the labels in view, then the ID labels), types an unparseable answer (the preview
shows the parser's error, the send button stays off), an injected ``<script>`` (shown as text,
never run), then a plain sentence (the preview shows its template text and the pairing on the
images) and sends it; the second browser sees it answered. The robot's later questions
(refinements) are answered as the oracle would, and the episode succeeds; the gateway's
correspondence memory lists what it remembered. A request or socket
without the token gets 401. With ``ABA_CONSOLE_SCREENSHOT=FILE`` the screenshot is written there
too (docs/expert-console.png comes from this test, at 1500 × 900).

A user's own object (``docs/examples/screwdriver``: the sim and the matcher given its catalogue)
is answered with a sentence that does not name it ("it goes in like the pen": the one OOD object
in view is meant), and that episode succeeds too.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import pytest

from aba.loop.rollout import run_episode
from aba.video import IdFrames
from aba_proto import Keys
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.transport import client_config, free_port, open_session
from services.expert.oracle import load_correspondences
from services.expert.web.app import TOKEN_ENV

from ..conftest import CKPT, shipped_launcher

TASK, CONDITION, SEED = "object-in-cup", "pencil", 5000
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]

pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (Debian: apt-get install chromium; "
                                                ".ci/run installs it)"),
    pytest.mark.timeout(240),
]


def _episode(launcher: Launcher, out: dict, condition: str = CONDITION, seed: int = SEED) -> None:
    session = open_session(client_config(launcher.endpoint))
    keys = Keys(launcher.namespace)
    pool = MatcherPool(session, keys)
    try:
        pool.wait_for(1, timeout=30)
        out["rec"] = run_episode(session, keys, TASK, condition, seed, "aba", pool=pool, timeout=30,
                                 id_frames=IdFrames(CKPT / TASK, TASK).frame, name_scene=True)
    except BaseException as exc:
        out["error"] = exc
    finally:
        pool.close()
        session.close()


def _pending(page) -> list[str]:
    return page.eval_on_selector_all("#queue .question", "ns => ns.map(n => n.dataset.id)")


def _wait_question(page, done: set[str], episode: threading.Thread, timeout: float = 60) -> str | None:
    """The id of the next waiting question not answered yet, or None once the episode is over."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        fresh = [q for q in _pending(page) if q not in done]
        if fresh:
            return fresh[0]
        if not episode.is_alive():
            return None
        time.sleep(0.1)
    raise AssertionError(f"no question in the console within {timeout:.0f} s")


def _open(page, qid: str) -> None:
    page.click(f'#queue .question[data-id="{qid}"]')
    page.wait_for_function("qid => document.querySelector('#queue .question.selected')?.dataset.id === qid", arg=qid)


def _answer_refinements(page, done: set[str], episode: threading.Thread, say: list[str]) -> None:
    """Answer the robot's later questions (refinements) until the episode ends: the k-th with the
    first k + 1 lines of ``say``, as the oracle would."""
    k = 1
    while (qid := _wait_question(page, done, episode)) is not None:
        _open(page, qid)
        text = "\n".join(say[: k + 1])
        page.fill("#answer", text)
        page.wait_for_function("t => !document.querySelector('#send').disabled && "
                               "document.querySelector('#answer').value === t", arg=text)
        page.click("#send")
        done.add(qid)
        k += 1


def _no_token(port: int) -> tuple[int, int]:
    """HTTP status of a state request and of a socket opened without the token."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    try:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=5)
        http = 200
    except urllib.error.HTTPError as exc:
        http = exc.code
    try:
        connect(f"ws://127.0.0.1:{port}/ws", open_timeout=5).close()
        ws = 101
    except InvalidStatus as exc:
        ws = exc.response.status_code
    return http, ws


def _holding(launcher: Launcher, secret: str) -> set[str]:
    """The services whose process environment holds ``secret`` (read from /proc)."""
    service = {s.instance_id: s.service for s in launcher.specs}
    return {service[iid] for iid, p in launcher.procs.items()
            if secret.encode() in Path(f"/proc/{p.pid}/environ").read_bytes()}


def test_a_person_answers_in_the_browser_and_the_episode_succeeds(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="the Python driver is in the dev extras (playwright)")
    token, port = uuid.uuid4().hex, free_port()
    expert = ["--expert", "web", "--http", f"127.0.0.1:{port}", "--timeout", "60",
              "--memory", str(tmp_path / "memory.sqlite"), "--checkpoints", str(CKPT)]
    say = load_correspondences().objects["pencil"].say
    url = f"http://127.0.0.1:{port}/?token={token}"
    launcher = shipped_launcher(preload=(TASK,), more={"expert": expert}, service_env={"expert": {TOKEN_ENV: token}})
    with launcher, sync_api.sync_playwright() as pw:
        launcher.wait_ready(90)
        assert _no_token(port) == (401, 401)
        assert _holding(launcher, token) == {"expert"}  # the token is in the gateway's environment only
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        a = browser.new_context(viewport={"width": 1500, "height": 900}).new_page()
        b = browser.new_context().new_page()
        errors: list[str] = []
        for page in (a, b):
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(url)
        out: dict = {}
        episode = threading.Thread(target=_episode, args=(launcher, out), daemon=True)
        episode.start()

        # the first question, with its images, in both browsers
        done: set[str] = set()
        first = _wait_question(a, done, episode)
        assert first is not None, out
        _open(a, first)
        b.wait_for_selector(f'#queue .question[data-id="{first}"]')
        assert a.locator("#cameras img").count() == 2  # front and wrist
        assert "pencil" in a.eval_on_selector_all("#cameras .layer", "ns => ns.map(n => n.dataset.label)")
        assert a.locator("#candidates img").count() >= 1  # the retrieved ID frames
        assert "no description yet" in a.inner_text("#q-why")
        a.wait_for_function("document.querySelector('#q-countdown .left').textContent.endsWith(' s left')", timeout=5000)

        # the answer box completes the templates, then the labels in view, then the ID labels
        a.fill("#answer", "")  # (a proposal may have pre-filled it)
        a.type("#answer", "ma", delay=10)
        for pick in ("match", "match pencil with", "match pencil with pen"):
            a.click(f'#suggestions .suggestion:text-is("{pick}")')
        assert a.input_value("#answer") == "match pencil with pen"
        a.wait_for_selector('#preview .pair[data-ood="pencil"][data-id="pen"]')
        # unparseable: the parser's error, nothing can be sent
        a.fill("#answer", "")
        a.type("#answer", "match pencil with crayon", delay=10)
        a.wait_for_selector("#preview.bad")
        assert "unknown ID label 'crayon'" in a.inner_text("#preview .perror") and a.is_disabled("#send")
        # an injected script is shown as text and never runs
        a.fill("#answer", "")
        a.type("#answer", "<script>window.injected = 1</script>", delay=5)
        a.wait_for_function("() => document.querySelector('#preview .perror')?.textContent.includes('<script>')")
        assert a.evaluate("window.injected") is None and a.locator("#preview script").count() == 0
        assert a.is_disabled("#send")
        # a plain sentence: its template text and the pairing on the images, confirmed by sending
        a.fill("#answer", "")
        a.type("#answer", "the pencil works like the pen", delay=10)
        a.wait_for_selector('#preview .pair[data-ood="pencil"][data-id="pen"]')
        assert "match pencil with pen" in a.inner_text("#preview .template")
        assert a.locator('#cameras .layer.paired[data-label="pencil"]').count() >= 1
        assert a.locator('#id-labels .chip.paired[data-label="pen"]').count() == 1
        assert a.locator('#candidates .layer.paired[data-label="pen"]').count() >= 1  # the pen in the ID frames
        assert a.inner_text("#send") == "Send as: match pencil with pen" and not a.is_disabled("#send")
        shot = tmp_path / "expert-console.png"
        a.screenshot(path=str(shot), full_page=True)
        if os.environ.get("ABA_CONSOLE_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["ABA_CONSOLE_SCREENSHOT"])
        a.click("#send")
        done.add(first)

        # the second browser sees it answered
        b.wait_for_function(
            "qid => [...document.querySelectorAll('#episodes li.answered')].some(n => n.textContent.includes("
            "'match pencil with pen') && n.textContent.includes('browser'))", arg=first)
        assert first not in _pending(b)
        # the gateway remembered it, and the console lists it
        b.wait_for_selector('#memory tr[data-obj="pencil"]')

        _answer_refinements(a, done, episode, say)  # as the oracle would
        episode.join(60)
        assert "error" not in out, out.get("error")
        rec = out["rec"]
        a.wait_for_selector("#episodes .outcome.success")
        b.wait_for_selector("#episodes .outcome.success")
        assert errors == []
        browser.close()
    assert rec.success, rec
    assert rec.feedback_requests == len(done) and rec.expert_timeouts == 0
    assert rec.descriptions[0]["text"] == "match pencil with pen"


EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "screwdriver"


def test_a_users_object_is_answered_without_its_name_and_the_episode_succeeds(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="the Python driver is in the dev extras (playwright)")
    token, port = uuid.uuid4().hex, free_port()
    catalog = ["--catalog", str(EXAMPLE / "catalog.toml")]
    expert = ["--expert", "web", "--http", f"127.0.0.1:{port}", "--timeout", "60",
              "--memory", str(tmp_path / "memory.sqlite"), "--checkpoints", str(CKPT)]
    say = load_correspondences([EXAMPLE / "expert.toml"]).objects["screwdriver"].say
    launcher = shipped_launcher(preload=(TASK,), more={"expert": expert, "sim": catalog, "matcher": catalog},
                                service_env={"expert": {TOKEN_ENV: token}})
    with launcher, sync_api.sync_playwright() as pw:
        launcher.wait_ready(90)
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_context(viewport={"width": 1500, "height": 900}).new_page()
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.goto(f"http://127.0.0.1:{port}/?token={token}")
        out: dict = {}
        episode = threading.Thread(target=_episode, args=(launcher, out, "screwdriver", 7100), daemon=True)
        episode.start()
        done: set[str] = set()
        first = _wait_question(page, done, episode)
        assert first is not None, out
        _open(page, first)
        assert "screwdriver" in page.eval_on_selector_all("#cameras .layer", "ns => ns.map(n => n.dataset.label)")
        page.fill("#answer", "")
        page.type("#answer", "it goes in like the pen", delay=10)
        page.wait_for_selector('#preview .pair[data-ood="screwdriver"][data-id="pen"]')
        assert page.inner_text("#send") == "Send as: match screwdriver with pen"
        page.click("#send")
        done.add(first)
        _answer_refinements(page, done, episode, say)  # as the user's file says
        episode.join(60)
        assert "error" not in out, out.get("error")
        page.wait_for_selector("#episodes .outcome.success")
        assert errors == []
        browser.close()
    rec = out["rec"]
    assert rec.success, rec
    assert rec.descriptions[0]["text"] == "match screwdriver with pen"
