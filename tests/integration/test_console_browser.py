"""The web console's page in real headless Chromium, fast: the real :class:`Console` and
:class:`WebServer` in this process, fed hand-made questions (no services; the simulator only
renders the last test's observation), and a person's part played by Playwright.

What it shows: the memory table redraws after "forget"; a two-clause description stays two
clauses (one a line in its edit box, "; " where it is inlined) and a refused edit is said at its
row; nothing overflows a 1500 px window and the memory's description is shown whole; an answered
question's countdown stops; the browser that answered is named by its host, not its port; the
page loads without a failed request (its icon is inline); an unread sentence shows a suggestion
and the short forms (the grammar folded away), and a sentence that names no object while several
are in view offers one button per object. A simulated observation's question fits a 1500 px
window too.
"""

from __future__ import annotations

import contextlib
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from aba_proto import FeedbackRequest
from services.expert.memory import CorrespondenceMemory
from services.expert.proposals import Proposal
from services.expert.web.app import WebServer
from services.expert.web.console import AnswerRefused, Console

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
TASK = "object-in-cup"
TWO_CLAUSES = "match pencil with pen\nalign left and right edges of pencil with pen"
NAMES = ["background", "table", "robot", "wiper", "mug", "crumpled paper", "m&ms", "doritos", "crumpled napkin",
         "thumb tacks", "pen", "marker", "pencil"]

pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (Debian: apt-get install chromium; "
                                                ".ci/run installs it)"),
    pytest.mark.timeout(120),
]


def _req(rid: str = "q1", labels: tuple[str, ...] = ("pencil",), description: str = "",
         size: int = 96) -> FeedbackRequest:
    """A question as the gateway sends it: two cameras with their segmentation, five ID frames."""
    img = np.full((size, size, 3), (180, 140, 100), np.uint8)
    seg = np.zeros((size, size), np.uint8)
    seg[size // 2: size // 2 + 4, size // 8: size // 2] = 12  # pencil
    seg[: size // 3, size // 3: size // 2] = 2  # robot
    img[seg == 12] = (230, 60, 60)
    img[seg == 2] = (220, 220, 220)
    return FeedbackRequest(rid, "object-in-cup-pencil-5000-ff56c5", 8, TASK, "high-entropy" if description
                           else "no-description", description=description, entropy=0.9,
                           images={"front": img, "wrist": img}, candidate_images=[img] * 5,
                           candidate_modes=np.array([0, 1, 1, 0, 1], np.int32), labels=list(labels),
                           segmentation={"front": seg, "wrist": seg}, label_names=NAMES)


class Served:
    """A console and its web server on a free loopback port; questions asked from threads."""

    def __init__(self, memory: CorrespondenceMemory | None = None, checkpoints: Path | None = None) -> None:
        self.console = Console(timeout_s=60, checkpoints=checkpoints)
        self.console.memory = memory
        self.server = WebServer(self.console, port=0)
        self.answers: dict[str, list] = {}

    def ask(self, req: FeedbackRequest, proposal: Proposal | None = None) -> None:
        """Put ``req`` in the queue (the gateway's thread blocks in ``answer``) and wait until it is there."""
        out = self.answers.setdefault(req.request_id, [])

        def run() -> None:
            try:
                out.append(self.console.answer(req, proposal))
            except Exception as exc:
                out.append(exc)

        threading.Thread(target=run, daemon=True).start()
        deadline = time.monotonic() + 5
        while not any(q["id"] == req.request_id for q in self.console.snapshot()["questions"]):
            assert time.monotonic() < deadline, "the question never reached the console"
            time.sleep(0.01)

    def remember(self, obj: str, description: str) -> None:
        """An entry of the memory, written as from the page (the open pages are pushed it at once)."""
        self.console.memory_edit("remember", TASK, obj, description)

    def close(self) -> None:
        for q in self.console.snapshot()["questions"]:  # release the asking threads
            if q["state"] == "pending":
                with contextlib.suppress(AnswerRefused):  # answered meanwhile
                    self.console.submit(q["id"], "pass")
        self.server.stop()
        if self.console.memory is not None:
            self.console.memory.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="the Python driver is in the dev extras (playwright)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def served() -> Iterator[Served]:
    s = Served(CorrespondenceMemory(None))
    s.server.start()
    yield s
    s.close()


class Page:
    """A page of the console in its own browser context, with every error and failed request it saw."""

    def __init__(self, browser, url: str, width: int = 1280, height: int = 900) -> None:
        self.context = browser.new_context(viewport={"width": width, "height": height})
        self.context.set_default_timeout(5000)
        self.page = self.context.new_page()
        self.problems: list[str] = []
        self.page.on("pageerror", lambda exc: self.problems.append(f"page error: {exc}"))
        self.page.on("console", lambda m: m.type == "error" and self.problems.append(f"console: {m.text}"))
        self.page.on("requestfailed", lambda r: self.problems.append(f"failed: {r.url} {r.failure}"))
        self.page.on("response", lambda r: r.status >= 400 and self.problems.append(f"{r.status}: {r.url}"))
        self.page.goto(url)
        self.page.wait_for_selector("#conn.on")

    def __getattr__(self, name: str):
        return getattr(self.page, name)

    def open(self, qid: str) -> None:
        self.page.click(f'#queue .question[data-id="{qid}"]')
        self.page.wait_for_function("q => document.querySelector('#q-title').textContent !== '' && "
                                    "document.querySelector('#queue .question.selected')?.dataset.id === q", arg=qid)

    def type_answer(self, text: str, reads: bool = True) -> None:
        """Put ``text`` in the answer box and wait for its preview: it reads (Send is on, which it
        is only for the preview of the text in the box) or it does not."""
        self.page.fill("#answer", text)
        if reads:
            self.page.wait_for_function("t => document.querySelector('#answer').value === t && "
                                        "!document.querySelector('#send').disabled", arg=text)
        else:
            self.page.wait_for_selector("#preview.bad")

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def page(browser, served: Served) -> Iterator[Page]:
    p = Page(browser, served.server.url)
    yield p
    p.close()


def _memory_rows(page: Page) -> list[str]:
    return page.eval_on_selector_all("#memory tbody tr[data-obj]", "ns => ns.map(n => n.dataset.obj)")


# ---------------------------------------------------------------------------------------------- 1.
def test_forget_redraws_the_memory_table_at_once(served: Served, page: Page) -> None:
    served.remember("pencil", "match pencil with pen")
    served.remember("battery", "match battery with marker")
    page.wait_for_function("() => document.querySelectorAll('#memory tbody tr[data-obj]').length === 2")
    page.click('#memory tr[data-obj="battery"] button:text-is("forget")')
    page.wait_for_function("() => !document.querySelector('#memory tr[data-obj=\"battery\"]')", timeout=3000)
    assert _memory_rows(page) == ["pencil"] and served.console.memory.lookup(TASK, "battery") is None


def test_ask_again_redraws_the_row(served: Served, page: Page) -> None:
    served.remember("pencil", "match pencil with pen")
    served.console.memory.settle(TASK, "pencil", "match pencil with pen")  # as the gateway does: polled
    page.wait_for_selector('#memory tr[data-obj="pencil"] button:text-is("ask again")')
    page.click('#memory tr[data-obj="pencil"] button:text-is("ask again")')
    page.wait_for_selector('#memory tr[data-obj="pencil"] button:text-is("ask again")', state="detached", timeout=3000)
    assert not served.console.memory.lookup(TASK, "pencil").settled


def test_an_edit_is_not_wiped_by_a_push_and_the_table_catches_up_after(served: Served, page: Page) -> None:
    served.remember("pencil", "match pencil with pen")
    box = '#memory tr[data-obj="pencil"] textarea'
    page.fill(box, "match pencil with crayon")  # the focus stays in the box
    served.remember("battery", "match battery with marker")  # pushed while the person types
    page.wait_for_timeout(300)
    assert _memory_rows(page) == ["pencil"] and page.input_value(box) == "match pencil with crayon"
    page.click('#memory tr[data-obj="pencil"] button:text-is("save")')  # refused: the edit stays to be fixed
    page.wait_for_selector('#memory tr[data-obj="pencil"] .row-note.error')
    assert _memory_rows(page) == ["pencil"] and page.input_value(box) == "match pencil with crayon"
    page.click("#episodes-panel h2")  # done with it, unsaved
    page.wait_for_function("() => document.querySelectorAll('#memory tbody tr[data-obj]').length === 2")
    assert _memory_rows(page) == ["battery", "pencil"] and page.input_value(box) == "match pencil with pen"
    assert "does not parse" in page.inner_text('#memory tr[data-obj="pencil"] .row-note.error')  # still said


# ---------------------------------------------------------------------------------------------- 2.
def test_a_two_clause_description_saved_unchanged_is_accepted(served: Served, page: Page) -> None:
    served.remember("pencil", TWO_CLAUSES)
    box = '#memory tr[data-obj="pencil"] textarea'
    page.wait_for_selector(box)
    assert page.input_value(box) == TWO_CLAUSES  # one clause a line, not run together
    page.click('#memory tr[data-obj="pencil"] button:text-is("save")')
    page.wait_for_function("() => document.querySelector('#memory tr[data-obj=\"pencil\"] .row-note')?.textContent === 'saved'",
                           timeout=3000)
    assert page.locator('#memory tr[data-obj="pencil"] .row-note.error').count() == 0
    assert page.inner_text("#send-result") == ""
    assert served.console.memory.recall(TASK, "pencil") == TWO_CLAUSES


def test_a_refused_edit_is_said_at_its_row(served: Served, page: Page) -> None:
    served.remember("pencil", "match pencil with pen")
    served.remember("battery", "match battery with marker")
    served.ask(_req())
    page.open("q1")
    box = '#memory tr[data-obj="pencil"] textarea'
    page.fill(box, "match pencil with crayon")
    page.click('#memory tr[data-obj="pencil"] button:text-is("save")')
    page.wait_for_function("() => document.querySelector('#memory tr[data-obj=\"pencil\"] .row-note.error')?.textContent",
                           timeout=3000)
    assert "does not parse" in page.inner_text('#memory tr[data-obj="pencil"] .row-note.error')
    assert page.inner_text('#memory tr[data-obj="battery"] .row-note') == ""
    assert page.inner_text("#send-result") == ""  # not under the question's Send button
    assert page.input_value(box) == "match pencil with crayon"  # the edit is still there to fix
    assert served.console.memory.recall(TASK, "pencil") == "match pencil with pen"


def test_clauses_are_inlined_with_a_separator(served: Served, page: Page) -> None:
    served.ask(_req("q1", description=TWO_CLAUSES))
    page.open("q1")
    assert "description in force: “match pencil with pen; align left and right edges of pencil with pen”" in \
        page.inner_text("#q-meta")
    page.type_answer(TWO_CLAUSES)
    page.click("#send")
    page.wait_for_selector("#q-status.answered")
    inlined = "match pencil with pen; align left and right edges of pencil with pen"
    assert inlined in page.inner_text("#q-status")
    page.wait_for_function("t => document.querySelector('#episodes li.answered')?.textContent.includes(t)",
                           arg=inlined, timeout=3000)
    assert served.answers["q1"] == [TWO_CLAUSES]


# ---------------------------------------------------------------------------------------------- 3.
def test_nothing_overflows_a_1500px_window(browser, served: Served) -> None:
    served.remember("pencil", TWO_CLAUSES)
    served.remember("thumb tacks", "overlap thumb tacks with marker")
    served.ask(_req(), Proposal("match pencil with pen", "pencil", "pen", 0.9, "pencil's masks are closest in shape "
                                "to pen's (d² 1.3; marker 25.0); label similarity 0.29"))
    p = Page(browser, served.server.url, width=1500, height=900)
    try:
        p.open("q1")
        p.wait_for_selector('#memory tr[data-obj="pencil"] textarea')
        p.type_answer("hmm, tricky one", reads=False)  # the longest preview: the refusal with its forms
        sizes = p.evaluate("""() => {
            const r = document.querySelector('#memory-panel').getBoundingClientRect();
            const box = document.querySelector('#memory tr[data-obj="pencil"] textarea');
            return {page: document.documentElement.scrollWidth, window: window.innerWidth, right: r.right,
                    boxW: [box.scrollWidth, box.clientWidth], boxH: [box.scrollHeight, box.clientHeight]};
        }""")
        assert sizes["page"] <= sizes["window"], sizes
        assert sizes["right"] <= sizes["window"], sizes
        assert sizes["boxW"][0] <= sizes["boxW"][1] and sizes["boxH"][0] <= sizes["boxH"][1], sizes  # shown whole
        assert p.problems == []
    finally:
        p.close()


# ---------------------------------------------------------------------------------------------- 4. 5.
def test_an_answered_question_stops_its_countdown_and_names_the_browser_by_host(served: Served, page: Page) -> None:
    served.ask(_req())
    page.open("q1")
    page.wait_for_function("() => document.querySelector('#q-countdown .left').textContent.endsWith(' s left')")
    page.type_answer("match pencil with pen")
    page.click("#send")
    page.wait_for_selector("#q-status.answered")
    shown = page.inner_text("#q-countdown")
    time.sleep(1.5)
    assert page.inner_text("#q-countdown") == shown == "answered"
    assert page.inner_text("#q-status") == "answered by browser 127.0.0.1: match pencil with pen"
    assert served.console.snapshot()["questions"][0]["answered_by"] == "browser 127.0.0.1"
    assert served.answers["q1"] == ["match pencil with pen"]


# ---------------------------------------------------------------------------------------------- 6.
def test_the_page_loads_without_a_failed_request(browser, served: Served) -> None:
    served.ask(_req())
    p = Page(browser, served.server.url)
    try:
        p.open("q1")
        p.wait_for_timeout(500)  # a favicon request, if any, comes after the load
        assert p.problems == []
        assert p.evaluate("() => document.querySelector('link[rel=icon]').href").startswith("data:image/svg+xml")
    finally:
        p.close()


# ---------------------------------------------------------------------------------------------- 7.
def test_an_unread_sentence_shows_a_suggestion_and_the_short_forms(served: Served, page: Page) -> None:
    served.ask(_req())
    page.open("q1")
    page.type_answer("hmm, tricky one", reads=False)
    assert page.is_visible("#preview .perror") and page.is_disabled("#send")
    assert page.inner_text("#preview .suggested") == "match pencil with pen"
    assert len(page.query_selector_all("#preview .forms li")) == 4
    assert not page.is_visible("#preview .help")  # the grammar is folded behind "all forms"
    page.click("#preview details.all-forms summary:text-is('all forms')")
    assert page.is_visible("#preview .help") and "match <ood label> with <id label>" in page.inner_text("#preview .help")
    page.click("#preview .suggested")
    assert page.input_value("#answer") == "match pencil with pen"
    page.wait_for_selector('#preview.good .pair[data-ood="pencil"][data-id="pen"]')
    assert not page.is_disabled("#send")


def test_a_sentence_naming_no_object_offers_one_button_per_object_in_view(served: Served, page: Page) -> None:
    served.ask(_req(labels=("pencil", "battery")))
    page.open("q1")
    page.type_answer("it's basically a pen", reads=False)
    assert page.inner_text("#preview .perror") == "which object do you mean: pencil or battery?"
    assert page.eval_on_selector_all("#preview .choice", "ns => ns.map(n => n.textContent)") == ["pencil", "battery"]
    page.click('#preview .choice:text-is("battery")')
    assert page.input_value("#answer") == "match battery with pen"
    page.wait_for_selector('#preview.good .pair[data-ood="battery"][data-id="pen"]')
    assert not page.is_disabled("#send")


# ---------------------------------------------------------------------------------------------- a real one
def _observed_question() -> tuple[FeedbackRequest, Proposal | None]:
    """Step 8 of object-in-cup/pencil, seed 5000, as the gateway gets it: the simulator's images and
    segmentation, five ID frames drawn from the shipped mask index, the proposal from the shipped
    checkpoint."""
    from aba.video import IdFrames
    from aba_domain.catalog import labels_in_view
    from services.expert.proposals import Proposer
    from services.sim.env import AbaSimEnv

    from ..conftest import CKPT

    env = AbaSimEnv(TASK, "pencil", image_size=96)
    try:
        obs, _ = env.reset(seed=5000)
        demo = env.demonstrator()
        for _ in range(8):
            obs, *_ = env.step(demo.act())
        names = [env.labels.get(i, f"#{i}") for i in range(max(env.labels) + 1)]
        labels = labels_in_view(obs["segmentation"], env.labels)
    finally:
        env.close()
    frames = IdFrames(CKPT / TASK, TASK)
    req = FeedbackRequest("object-in-cup-pencil-5000-ff56c5-q1", "object-in-cup-pencil-5000-ff56c5", obs["step"], TASK,
                          "no-description", entropy=0.0, images=obs["images"],
                          candidate_images=[frames.frame(t, 8) for t in (3, 11, 17, 24, 30)],
                          candidate_modes=np.ones(5, np.int32), labels=labels, segmentation=obs["segmentation"],
                          label_names=names)
    return req, Proposer(CKPT).propose(req)


def test_a_real_observation_at_1500px(browser, tmp_path: Path) -> None:
    """A question of a simulated observation, its proposal, a plain answer and a two-clause memory
    entry fit a 1500 px window."""
    from aba_proto import EpisodeSummary

    from ..conftest import CKPT

    req, proposal = _observed_question()
    s = Served(CorrespondenceMemory(None), checkpoints=CKPT)  # the ID frames' layers and colours: the index's
    s.server.start()
    p = None
    try:
        earlier = FeedbackRequest("object-in-cup-battery-4999-0b1d2e-q1", "object-in-cup-battery-4999-0b1d2e", 6, TASK,
                                  "no-description", labels=["battery"])
        s.remember("battery", "match battery with marker\nalign left and right edges of battery with marker")
        s.console.answered_by_gateway(earlier, s.console.memory.recall(TASK, "battery"), "memory")
        s.console.memory.mark_used(TASK, "battery")
        s.console.on_episode(EpisodeSummary(earlier.episode_id, TASK, "battery", 4999, 96, {"in cup": True}, True))
        s.ask(req, proposal)
        p = Page(browser, s.server.url, width=1500, height=900)
        p.open(req.request_id)
        p.type_answer("the pencil works like the pen")
        p.wait_for_selector('#preview .pair[data-ood="pencil"][data-id="pen"]')
        sizes = p.evaluate("() => ({page: document.documentElement.scrollWidth, window: window.innerWidth, "
                           "right: document.querySelector('#memory-panel').getBoundingClientRect().right})")
        assert sizes["page"] <= sizes["window"] and sizes["right"] <= sizes["window"], sizes
        assert p.locator("#cameras .layer").count() >= 2 and p.locator("#candidates img").count() == 5
        assert p.problems == []
    finally:
        if p is not None:
            p.close()
        s.close()
