"""The web console in-process: plain sentences onto the templates, the live preview, first answer
wins, the gateway's timeout, the token on every request and socket, malformed socket messages."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from starlette.testclient import TestClient, WebSocketDenialResponse

from aba_proto import EpisodeSummary, FeedbackRequest
from services.expert.__main__ import expert_argv
from services.expert.plain import to_template
from services.expert.reading import read_answer, vocabulary
from services.expert.web.app import make_app, parse_http
from services.expert.web.console import AnswerRefused, Console
from services.expert.web.views import mask_layers

TOKEN = "t0ken-for-tests"


def _req(rid: str = "q1", labels: tuple[str, ...] = ("pencil",), task: str = "object-in-cup") -> FeedbackRequest:
    img = np.zeros((8, 8, 3), np.uint8)
    seg = np.zeros((8, 8), np.uint8)
    seg[2:5, 1:7] = 12  # pencil in the catalogue's label table
    seg[6:, :] = 2  # robot
    names = ["background", "table", "robot", "wiper", "mug", "crumpled paper", "m&ms", "doritos", "crumpled napkin",
             "thumb tacks", "pen", "marker", "pencil"]
    return FeedbackRequest(rid, "ep1", 3, task, "no-description", images={"front": img, "wrist": img},
                           candidate_images=[img, img], candidate_modes=np.array([0, 1], np.int32),
                           labels=list(labels), segmentation={"front": seg}, label_names=names)


def _asked(console: Console, req: FeedbackRequest) -> tuple[threading.Thread, list]:
    out: list = []

    def ask() -> None:
        try:
            out.append(console.answer(req))
        except Exception as exc:
            out.append(exc)

    t = threading.Thread(target=ask, daemon=True)
    t.start()
    deadline = time.monotonic() + 5
    while not any(q["id"] == req.request_id for q in console.snapshot()["questions"]):
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return t, out


@pytest.mark.parametrize(("sentence", "template"), [
    ("the pencil works like the pen", "match pencil with pen"),
    ("The pen works like the pencils", "match pencil with pen"),  # the OOD object is the one in view
    ("use the pencil as a marker and align the left edges", "match pencil with marker\nalign left edge"),
    ("overlap the pencil with the pen", "overlap pencil with pen"),
    ("looks fine, keep going", "pass"),
    ("the crayon works like the pen", "match pencil with pen"),  # a name it does not know: the object in view
    ("it's basically a pen", "match pencil with pen"),  # no object named: the one OOD object in view
    ("it goes in like the pen", "match pencil with pen"),
    ("I have no opinion on the pen", None),  # it says no
    ("the pen", None),  # no likeness said
])
def test_plain_sentences_map_onto_the_templates(sentence: str, template: str | None) -> None:
    v = vocabulary(_req())
    assert to_template(sentence, v.ood, v.id, v.in_view) == template


def test_several_objects_in_view_and_none_named_the_reading_asks_which() -> None:
    v = vocabulary(_req(labels=("pencil", "battery")))
    r = read_answer("it's basically a pen", v)
    assert not r["ok"] and r["error"] == "which object do you mean: pencil or battery?"
    assert r["choices"] == [{"ood": "pencil", "text": "match pencil with pen"},
                            {"ood": "battery", "text": "match battery with pen"}]
    assert read_answer("the battery is basically a marker", v)["text"] == "match battery with marker"


def test_an_unread_sentence_gets_a_suggestion_for_what_is_in_view() -> None:
    r = read_answer("hmm, tricky one", vocabulary(_req()))
    assert not r["ok"] and r["suggestion"] == "match pencil with pen" and len(r["forms"]) == 4 and r["help"]


def test_preview_pairs_maps_or_gives_the_parsers_error() -> None:
    v = vocabulary(_req())
    p = read_answer("match pencil with pen; align left edge", v)
    assert p["ok"] and not p["mapped"] and p["pairs"] == [{"ood": "pencil", "id": "pen", "kinds": ["overlap", "left"],
                                                           "in_view": True}]
    p = read_answer("pencils work like pens", v)
    assert p["ok"] and p["mapped"] and p["text"] == "match pencil with pen"
    p = read_answer("match pencil with crayon", v)
    assert not p["ok"] and "unknown ID label 'crayon'" in p["error"] and "match <ood label> with <id label>" in p["help"]
    assert "pen" in v.id and "marker" in v.id and "pencil" not in v.id


def test_mask_layers_name_the_segments_and_leave_out_background() -> None:
    req = _req()
    layers = mask_layers(req.segmentation["front"], dict(enumerate(req.label_names)))
    assert [x["label"] for x in layers] == ["robot", "pencil"]
    pencil = layers[1]
    assert pencil["src"].startswith("data:image/png;base64,") and abs(pencil["cy"] - 3.5 / 8) < 1e-6


def test_first_answer_wins_and_bad_answers_are_refused() -> None:
    console = Console(timeout_s=10)
    t, out = _asked(console, _req())
    with pytest.raises(AnswerRefused, match="does not parse"):
        console.submit("q1", "match pencil with crayon")
    with pytest.raises(AnswerRefused, match="confirm its template text"):
        console.submit("q1", "the pencil works like the pen")  # a plain sentence is confirmed first
    with pytest.raises(AnswerRefused, match="no question"):
        console.submit("nope", "pass")
    assert console.submit("q1", "match pencil with pen", "alice") == "match pencil with pen"
    with pytest.raises(AnswerRefused, match="already answered by alice"):
        console.submit("q1", "pass", "bob")
    t.join(5)
    assert out == ["match pencil with pen"]
    q = console.snapshot()["questions"][0]
    assert q["state"] == "answered" and q["answered_by"] == "alice" and "cameras" not in q


def test_a_question_nobody_answers_times_out_and_a_late_answer_is_refused() -> None:
    console = Console(timeout_s=0.3)
    t, out = _asked(console, _req())
    t.join(5)
    assert isinstance(out[0], TimeoutError)
    assert console.snapshot()["questions"][0]["state"] == "timed-out"
    with pytest.raises(AnswerRefused, match="timed-out"):
        console.submit("q1", "match pencil with pen")


def test_episode_outcome_is_kept_with_its_questions() -> None:
    console = Console(timeout_s=5)
    t, _ = _asked(console, _req())
    console.submit("q1", "match pencil with pen")
    t.join(5)
    console.on_episode(EpisodeSummary("ep1", "object-in-cup", "pencil", 7, 120, {"A": True}, True))
    ep = console.snapshot()["episodes"][0]
    assert ep["outcome"]["success"] and ep["questions"][0]["answer"] == "match pencil with pen"


def test_every_request_and_socket_needs_the_token() -> None:
    client = TestClient(make_app(Console(timeout_s=5), TOKEN))
    for path in ("/", "/api/state", "/static/console.js", "/static/../service.py"):
        assert client.get(path).status_code == 401, path
    assert client.get("/?token=wrong").status_code == 401
    assert client.get("/api/state", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect("/ws"):
        pass
    assert denied.value.status_code == 401
    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect(
            f"/ws?token={TOKEN}", headers={"origin": "http://elsewhere.example"}):
        pass  # another origin, even with the token
    assert denied.value.status_code == 403
    with client.websocket_connect(f"/ws?token={TOKEN}", headers={"origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "state"
    page = client.get(f"/?token={TOKEN}")
    assert page.status_code == 200 and "ABA expert console" in page.text
    assert client.get("/static/console.js").status_code == 200  # the cookie the page set
    assert client.get("/static/nothing.js").status_code == 404


def test_the_cookie_is_named_for_the_port_so_two_consoles_on_a_host_keep_theirs() -> None:
    app = make_app(Console(timeout_s=5), TOKEN)
    a, b = TestClient(app, base_url="http://127.0.0.1:8001"), TestClient(app, base_url="http://127.0.0.1:8002")
    a.get(f"/?token={TOKEN}")
    assert set(a.cookies.keys()) == {"aba_console_token_8001"}
    assert a.get("/api/state").status_code == 200  # by the cookie alone
    b.cookies.set("aba_console_token_8001", TOKEN)  # the other console's cookie does not open this one
    assert b.get("/api/state").status_code == 401


def test_uvicorn_itself_refuses_a_socket_message_over_the_limit() -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from services.expert.web.app import MAX_MESSAGE, WebServer

    server = WebServer(Console(timeout_s=5), "127.0.0.1", 0, TOKEN)
    server.start()
    try:
        with connect(f"ws://127.0.0.1:{server.port}/ws?token={TOKEN}", open_timeout=5, max_size=None) as ws:
            assert '"state"' in ws.recv(timeout=5)
            ws.send("x" * (MAX_MESSAGE + 1))
            with pytest.raises(ConnectionClosed) as closed:
                for _ in range(10):
                    ws.recv(timeout=5)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009  # message too big
    finally:
        server.stop()


def test_socket_previews_answers_and_survives_malformed_messages() -> None:
    console = Console(timeout_s=10)
    client = TestClient(make_app(console, TOKEN))
    t, out = _asked(console, _req())
    with client.websocket_connect(f"/ws?token={TOKEN}") as a, client.websocket_connect(f"/ws?token={TOKEN}") as b:
        assert a.receive_json()["type"] == "state" and b.receive_json()["type"] == "state"
        for bad in ("{not json", "[1, 2]", '{"op": "launch"}', '{"op": "answer", "id": 3}', "x" * 70000,
                    '{"op": "remember", "task": 1, "obj": null}'):
            a.send_text(bad)
            reply = a.receive_json()
            assert reply["type"] == "error" and reply["error"], bad
        a.send_bytes(b"\x00\x01")
        assert "text frames only" in a.receive_json()["error"]  # and the socket stays open
        a.send_json({"op": "preview", "id": "q1", "text": "the pencil works like the pen"})
        reply = a.receive_json()
        assert reply["result"]["mapped"] and reply["result"]["text"] == "match pencil with pen"
        a.send_json({"op": "answer", "id": "q1", "text": "<script>alert(1)</script>"})
        assert "does not parse" in a.receive_json()["error"]
        a.send_json({"op": "answer", "id": "q1", "text": "match pencil with pen"})
        replies = [a.receive_json() for _ in range(2)]
        assert {"type": "answered", "id": "q1", "text": "match pencil with pen"} in replies
        while True:  # b is pushed the answered state
            snap = b.receive_json()
            if snap["type"] == "state" and snap["questions"][0]["state"] == "answered":
                break
        b.send_json({"op": "answer", "id": "q1", "text": "pass"})
        reply = b.receive_json()
        while reply["type"] == "state":  # more pushes may come first
            reply = b.receive_json()
        assert "already answered" in reply["error"]
    t.join(5)
    assert out == ["match pencil with pen"]


def test_flags() -> None:
    assert expert_argv(["--mode", "web", "--http", ":0"]) == ["--expert", "web", "--http", ":0"]
    assert expert_argv(["--mode=web"]) == ["--expert", "web"]
    assert expert_argv(["--mode", "peer"]) == ["--mode", "peer"]
    assert parse_http("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_http(":0") == ("127.0.0.1", 0)
    assert parse_http("[::1]:80") == ("::1", 80)
    for bad in ("nope", "1.2.3.4:99999", "host:"):
        with pytest.raises(ValueError, match="--http"):
            parse_http(bad)


def test_a_proposal_goes_with_the_question() -> None:
    from services.expert.proposals import Proposal

    console = Console(timeout_s=5)
    proposal = Proposal("match pencil with pen", "pencil", "pen", 0.9, "shapes alike")
    out: list = []
    t = threading.Thread(target=lambda: out.append(console.answer(_req(), proposal)), daemon=True)
    t.start()
    deadline = time.monotonic() + 5
    while not console.snapshot()["questions"]:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    q = console.snapshot()["questions"][0]
    assert q["proposal"]["text"] == "match pencil with pen" and q["proposal"]["confidence"] == 0.9
    console.submit(q["id"], q["proposal"]["text"])  # confirmed as is
    t.join(5)
    assert out == ["match pencil with pen"]


def test_the_memory_is_listed_edited_and_forgotten_over_the_socket(tmp_path) -> None:
    from services.expert.memory import CorrespondenceMemory

    console = Console(timeout_s=5)
    console.memory = CorrespondenceMemory(tmp_path / "memory.sqlite")
    console.memory.remember("object-in-cup", "pencil", "match pencil with pen")
    client = TestClient(make_app(console, TOKEN))
    with client.websocket_connect(f"/ws?token={TOKEN}") as ws:
        snap = ws.receive_json()
        assert [(e["obj"], e["description"]) for e in snap["memory"]] == [("pencil", "match pencil with pen")]
        ws.send_json({"op": "remember", "task": "object-in-cup", "obj": "pencil", "description": "match pencil with crayon"})
        assert "does not parse" in ws.receive_json()["error"]  # nothing lost: the entry is as it was
        ws.send_json({"op": "remember", "task": "object-in-cup", "obj": "pencil",
                      "description": "match pencil with pen; align left edge"})
        replies = [ws.receive_json() for _ in range(2)]
        state = next(r for r in replies if r["type"] == "state")
        assert state["memory"][0]["description"] == "match pencil with pen; align left edge"
        assert not state["memory"][0]["settled"]
        console.memory.settle("object-in-cup", "pencil", "match pencil with pen; align left edge")
        ws.send_json({"op": "unsettle", "task": "object-in-cup", "obj": "pencil"})  # ask me again
        replies = [ws.receive_json() for _ in range(2)]
        assert next(r for r in replies if r["type"] == "memory")["op"] == "unsettle"
        assert not console.memory.lookup("object-in-cup", "pencil").settled
        ws.send_json({"op": "forget", "task": "object-in-cup", "obj": "pencil"})
        replies = [ws.receive_json() for _ in range(2)]
        assert next(r for r in replies if r["type"] == "state")["memory"] == []
        ws.send_json({"op": "forget", "task": "object-in-cup", "obj": "pencil"})
        assert "nothing remembered" in ws.receive_json()["error"]
    console.memory.close()
    assert Console().memory_entries() is None  # no memory: the panel says so


def test_id_frames_drawn_from_the_mask_index_are_split_into_labelled_layers(tmp_path) -> None:
    from aba_domain.mask_index import mask_colour

    labels = ["robot", "mug", "pen", "marker"]
    frame = np.zeros((8, 8, 3), np.uint8)
    frame[1:3, :] = mask_colour(2)  # pen
    frame[5:, 4:] = mask_colour(1)  # mug
    from services.expert.web.views import drawn_mask_layers

    layers = drawn_mask_layers(frame, labels)
    assert sorted(x["label"] for x in layers) == ["mug", "pen"]
    rgb = frame.copy()
    rgb[0, 0] = (12, 34, 56)  # a colour no label is drawn in: an RGB frame, no layers
    assert drawn_mask_layers(rgb, labels) == []
    # with the shipped checkpoint the ID vocabulary is the index's own
    console = Console(timeout_s=5, checkpoints=Path(__file__).resolve().parents[2] / "checkpoints")
    assert console.index_labels("object-in-cup") == labels
    assert Console(timeout_s=5, checkpoints=tmp_path).index_labels("object-in-cup") is None  # none there: the catalogue's


def test_rgb_id_frames_are_outlined_from_their_rows_in_the_mask_index() -> None:
    """A question's RGB frames name their rows (``candidate_ids``); the console outlines each
    row's ID objects from the checkpoint's mask index, and gives each mode its path's colour."""
    from aba.video import IdFrames
    from aba_domain.id_frames import mode_colour

    ckpt = Path(__file__).resolve().parents[2] / "checkpoints"
    ids = np.array([[0, 5], [7, 30]], np.int32)
    frames = IdFrames(ckpt / "object-in-cup", "object-in-cup")
    imgs = [frames.frame(int(t), int(s), m) for (t, s), m in zip(ids, (0, 1), strict=True)]
    req = FeedbackRequest("q1", "ep1", 3, "object-in-cup", "no-description", images={"front": imgs[0]},
                          candidate_images=imgs, candidate_modes=np.array([0, 1], np.int32), candidate_ids=ids,
                          labels=["pencil"])
    console = Console(timeout_s=5, checkpoints=ckpt)
    t, _ = _asked(console, req)
    [q] = console.snapshot()["questions"]
    view = console._questions[q["id"]].view
    cands = view["candidates"]
    assert [c["mode_colour"] for c in cands] == ["#{:02x}{:02x}{:02x}".format(*mode_colour(m)) for m in (0, 1)]
    for c in cands:
        assert {"robot", "mug"} <= {x["label"] for x in c["layers"]}, c["layers"]  # outlined although in colour
    console.submit(q["id"], "pass", "test")
    t.join(5)


def test_the_countdown_is_the_gateways_and_memory_answers_join_the_episode() -> None:
    console = Console(timeout_s=10)
    console.arrived("q1")
    t0 = time.time()
    time.sleep(0.2)
    t, _ = _asked(console, _req())
    q = console.snapshot()["questions"][0]
    assert q["asked_at"] <= t0 + 0.05 and abs(q["deadline"] - q["asked_at"] - 10) < 1e-6
    console.submit("q1", "match pencil with pen")
    t.join(5)
    console.answered_by_gateway(_req("q2"), "match pencil with pen", "memory")
    rows = console.snapshot()["episodes"][0]["questions"]
    assert [(r["id"], r["answered_by"]) for r in rows][-1] == ("q2", "memory")


def test_aba_up_refuses_a_bad_console_address() -> None:
    from typer.testing import CliRunner

    from aba.cli.main import app

    result = CliRunner().invoke(app, ["up", "--expert", "web", "--expert-http", "nope", "--check"])
    assert result.exit_code == 2 and "--expert-http" in result.output
    result = CliRunner().invoke(app, ["up", "--expert", "browser", "--check"])
    assert result.exit_code == 2 and "oracle, web or none" in result.output
