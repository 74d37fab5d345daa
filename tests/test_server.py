"""The policy server over real sockets on 127.0.0.1: answers equal the local policy's, no client can
stall the others (idle, lying or dying connections), bad bodies are clear 4xx answers, the shared
token, sessions and batching. Every wait is bounded."""

import io
import json
import socket
import struct
import threading
import time

import numpy as np
import pytest
from PIL import Image

from ecot_jax.client import wire
from ecot_jax.client.http import PolicyClient, PolicyServerError
from ecot_jax.inference.decoding import Freeze
from ecot_jax.inference.policy_server import PolicyServer, ServerLimits
from ecot_jax.inference.server import build_parser, exposure_warning, main
from ecot_jax.testing.demo_policy import demo_policy
from ecot_jax.testing.random_checkpoint import demo_checkpoint

READ_TIMEOUT_S = 1.5


@pytest.fixture(scope="module")
def demo():
    return demo_checkpoint()


@pytest.fixture(scope="module")
def policy(demo):
    return demo_policy(max_new_tokens=160)


@pytest.fixture(scope="module")
def local_answers(demo, policy):
    """What the local policy answers for each demo example (one step from a fresh episode)."""
    _, examples = demo
    answers = []
    for example in examples:
        policy.reset()
        answers.append(policy.step(example.image, example.instruction))
    policy.reset()
    return answers


@pytest.fixture(scope="module")
def server(policy, local_answers):
    # Batches of at most 2 rows: one extra compiled batch size for the batching tests.
    server = PolicyServer(policy, "127.0.0.1", 0, batch_window_s=0.1, max_batch=2,
                          limits=ServerLimits(read_timeout_s=READ_TIMEOUT_S, max_body_bytes=4 << 20,
                                              max_image_pixels=512 * 512, max_instruction_chars=200)).start()
    yield server
    server.close()


def raw_exchange(port: int, data: bytes, *, close_write: bool = True, timeout_s: float = 10.0) -> tuple[int, dict]:
    """Send `data` on a fresh connection and read the reply until the server closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(data)
        if close_write:
            sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body or b"{}")


def post(path: str, body: bytes, extra_headers: str = "") -> bytes:
    return (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Length: {len(body)}\r\n{extra_headers}\r\n").encode() + body


def timed_health(url: str) -> float:
    began = time.monotonic()
    assert PolicyClient(url, timeout_s=5).health()["unnorm_key"] == "bridge_orig"
    return time.monotonic() - began


# -- wire format (no server) ---------------------------------------------------------------------
def png_bytes(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def test_wire_round_trips_and_refuses_bad_images_before_decoding():
    image = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    for encoding in ("png", "raw"):
        spec, payload = wire.encode_image(image, encoding)
        header, rest = wire.unpack_body(wire.pack_body({"image": spec}, payload))
        np.testing.assert_array_equal(wire.decode_image(header["image"], rest), image)
    # A decompression bomb: a valid PNG header announcing 100000 x 100000 pixels is refused from
    # its IHDR, before Pillow inflates anything.
    bomb = bytearray(png_bytes(np.zeros((1, 1, 3), np.uint8)))
    bomb[16:24] = struct.pack(">II", 100_000, 100_000)
    with pytest.raises(wire.WireError, match="100000x100000 = 10000000000 pixels exceeds the limit"):
        wire.decode_image({"encoding": "png"}, bytes(bomb))
    with pytest.raises(wire.WireError, match="not a PNG"):
        wire.decode_image({"encoding": "png"}, b"GIF89a" + bytes(40))
    with pytest.raises(wire.WireError, match="could not be decoded"):
        wire.decode_image({"encoding": "png"}, png_bytes(image)[:40])
    with pytest.raises(wire.WireError, match="needs 105 bytes"):
        wire.decode_image({"encoding": "raw", "shape": [5, 7, 3]}, image.tobytes()[:17])
    with pytest.raises(wire.WireError, match="is not \\[H, W, 3\\]"):
        wire.decode_image({"encoding": "raw", "shape": [5, 7, 4]}, bytes(140))
    with pytest.raises(wire.WireError, match="both sides must be >= 1"):
        wire.decode_image({"encoding": "raw", "shape": [-5, -7, 3]}, b"")
    with pytest.raises(wire.WireError, match="announces 100 bytes"):
        wire.unpack_body(b"\x00\x00\x00\x64{}")
    with pytest.raises(wire.WireError, match="not UTF-8 JSON"):
        wire.unpack_body(b"\x00\x00\x00\x02{x")
    with pytest.raises(wire.WireError, match="must be a string"):
        wire.validate_instruction(5)
    with pytest.raises(wire.WireError, match="more than the limit of 8"):
        wire.validate_instruction("x" * 9, max_chars=8)


# -- the answers ---------------------------------------------------------------------------------
def test_client_gets_the_same_answer_as_the_local_policy(demo, server, local_answers):
    _, examples = demo
    png, raw = PolicyClient(server.url, session="t-equal"), PolicyClient(server.url, encoding="raw", session="t-raw")
    reply = png.act(examples[0].image, examples[0].instruction)
    local = local_answers[0]
    assert reply["chain_text"] == local.chain_text == examples[0].chain
    np.testing.assert_array_equal(reply["action"], local.action)
    assert reply["action_valid"] and reply["parsed"]["move"] == "move left"
    assert reply["parsed"]["objects"][0] == ["the cup", [1, 2, 3, 4]]
    np.testing.assert_array_equal(raw.act(examples[0].image, examples[0].instruction)["action"], local.action)
    edited = examples[0].chain.replace("move left", "move right")
    assert png.correct(edited, hold_steps=1, scope="chain")["ok"]
    corrected = png.act(examples[0].image, examples[0].instruction)
    assert corrected["source"] == "corrected" and corrected["parsed"]["move"] == "move right"
    assert png.reset()["ok"] and server.pool.step_index("t-equal") == 0


def test_concurrent_clients_are_batched_and_get_their_own_answers(demo, server, local_answers):
    _, examples = demo
    before = server.batcher.batches_run
    replies, errors = {}, []

    def client(index):
        try:
            example = examples[index % 2]
            replies[index] = PolicyClient(server.url, session=f"t-batch-{index}").act(example.image,
                                                                                       example.instruction)
        except Exception as error:  # surfaced below
            errors.append(error)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors and len(replies) == 4
    for index, reply in replies.items():
        assert reply["chain_text"] == local_answers[index % 2].chain_text
        np.testing.assert_array_equal(reply["action"], local_answers[index % 2].action)
    assert server.batcher.batches_run - before < 4            # some requests shared a generator call
    assert max(reply["batch_size"] for reply in replies.values()) == 2
    # /act_batch: one request, one step per session, distinct sessions required.
    client = PolicyClient(server.url, encoding="raw")
    batch = client.act_batch([e.image for e in examples], [e.instruction for e in examples], ["t-b-0", "t-b-1"])
    assert [r["chain_text"] for r in batch] == [a.chain_text for a in local_answers]
    with pytest.raises(PolicyServerError, match="400.*distinct sessions"):
        client.act_batch([examples[0].image] * 2, [examples[0].instruction] * 2, ["t-b-0", "t-b-0"])


def test_sessions_keep_their_own_episode_state(demo, policy):
    _, examples = demo
    frozen = policy.with_options(reuse=Freeze(every=3))
    server = PolicyServer(frozen, "127.0.0.1", 0, batch_window_s=0.0).start()
    try:
        a, b = PolicyClient(server.url, session="a"), PolicyClient(server.url, session="b")
        example = examples[0]
        assert a.act(example.image, example.instruction)["source"] == "full"
        assert a.act(example.image, example.instruction)["source"] == "frozen"
        assert b.act(example.image, example.instruction)["source"] == "full"    # b's own episode
        b.reset()
        assert a.act(example.image, example.instruction)["source"] == "frozen"  # untouched by b's reset
        assert server.pool.step_index("a") == 3 and server.pool.step_index("b") == 0
    finally:
        server.close()


# -- no client stalls the others -----------------------------------------------------------------
def test_idle_lying_and_dying_clients_never_block_the_others(demo, server, local_answers):
    _, examples = demo
    port = server.port
    idle = socket.create_connection(("127.0.0.1", port))                  # connects, says nothing
    slow = socket.create_connection(("127.0.0.1", port))                  # promises 1000 bytes, sends 10
    slow.sendall(post("/act", b"")[:-4].replace(b"Content-Length: 0", b"Content-Length: 1000") + b"\r\n\r\n"
                 + b"x" * 10)
    try:
        assert timed_health(server.url) < 1.0                             # served while both hang
        assert raw_exchange(port, post("/act", b"").replace(b"Content-Length: 0", b"Content-Length: -1")) == \
            (400, {"error": "Content-Length '-1' is not a non-negative integer"})
        status, reply = raw_exchange(port, b"POST /act HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 411 and "needs a Content-Length" in reply["error"]
        status, reply = raw_exchange(port, b"POST /act HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n")
        assert status == 411 and "chunked" in reply["error"]
        status, reply = raw_exchange(port, b"POST /act HTTP/1.1\r\nContent-Length: 99999999999\r\n\r\n")
        assert status == 413 and "exceeds the 4194304-byte limit" in reply["error"]
        # A robot that dies mid-send: half a body, then the socket closes.
        body = wire.pack_body({"instruction": examples[0].instruction, "image": {"encoding": "png"}},
                              png_bytes(examples[0].image))
        status, reply = raw_exchange(port, post("/act", body)[:-len(body) // 2])
        assert status == 400 and "body ended after" in reply["error"]
        reply = PolicyClient(server.url, session="t-after").act(examples[0].image, examples[0].instruction)
        assert reply["chain_text"] == local_answers[0].chain_text        # the policy still serves
        # The trickling client gets a 408 once its read deadline passes.
        slow.settimeout(READ_TIMEOUT_S + 5)
        answer = b""
        while chunk := slow.recv(65536):  # headers and body may come in separate packets
            answer += chunk
        assert answer.startswith(b"HTTP/1.0 408") and b"got 10 of 1000 bytes" in answer
    finally:
        idle.close()
        slow.close()


def test_bad_bodies_are_400s_that_say_what_is_wrong(demo, server):
    _, examples = demo
    image = examples[0].image

    def send(header, payload=b""):
        return raw_exchange(server.port, post("/act", wire.pack_body(header, payload)))

    bomb = bytearray(png_bytes(np.zeros((1, 1, 3), np.uint8)))
    bomb[16:24] = struct.pack(">II", 60_000, 60_000)
    png = {"encoding": "png"}
    cases = [
        (send({"instruction": "pick", "image": png}, bytes(bomb)), "exceeds the limit of 262144 pixels"),
        (send({"instruction": "pick", "image": png}, b"\xff\xd8\xff\xe0 a jpeg"), "not a PNG"),
        (send({"instruction": "pick", "image": {"encoding": "raw", "shape": [2, 2, 3]}}, b"123"), "needs 12 bytes"),
        (send({"instruction": "", "image": png}, png_bytes(image)), "instruction is empty"),
        (send({"instruction": ["pick"], "image": png}, png_bytes(image)), "must be a string, got list"),
        (send({"instruction": "x" * 201, "image": png}, png_bytes(image)), "201 characters, more than the limit"),
        (send({"instruction": "pick"}), "needs 'instruction' and 'image'"),
        (send({"instruction": "pick", "image": png, "session": "../etc"}), "is not 1-128 characters"),
        (raw_exchange(server.port, post("/act", b"\x00\x00\x00\x05{nope")), "not UTF-8 JSON"),
        (raw_exchange(server.port, post("/act", b"\x00\x00")), "shorter than its 4-byte"),
        (raw_exchange(server.port, post("/correct", wire.pack_body({"text": "TASK: x", "hold_steps": "2"}))),
         "'hold_steps' (an integer)"),
    ]
    for (status, reply), message in cases:
        assert status == 400 and message in reply["error"], (message, reply)
    status, reply = raw_exchange(server.port, post("/nope", b""))
    assert status == 404 and "POST one of" in reply["error"]


def test_shared_token_and_exposure_warning(policy):
    server = PolicyServer(policy, "127.0.0.1", 0, token="s3cret").start()
    try:
        with pytest.raises(PolicyServerError, match="401.*Authorization: Bearer") as caught:
            PolicyClient(server.url).health()
        assert caught.value.status == 401
        with pytest.raises(PolicyServerError, match="401"):
            PolicyClient(server.url, token="wrong").reset()
        assert PolicyClient(server.url, token="s3cret").health()["auth"] is True
    finally:
        server.close()
    assert exposure_warning("127.0.0.1", None) is None
    assert "no authentication" in exposure_warning("0.0.0.0", None)
    assert "plain HTTP" in exposure_warning("0.0.0.0", "s3cret")


def test_cli_user_errors_are_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    assert main(["--checkpoint", str(tmp_path / "missing"), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warning: listening on 0.0.0.0: this server has no authentication")
    assert "server: error: checkpoint directory" in err and "Traceback" not in err
    monkeypatch.setenv("ECOT_SERVER_TOKEN", "from-env")
    assert build_parser().parse_args(["--checkpoint", "x"]).token == "from-env"
    assert build_parser().parse_args(["--checkpoint", "x"]).constrain_actions is True   # a robot gets its action
    assert build_parser().parse_args(["--checkpoint", "x", "--no-constrain_actions"]).constrain_actions is False
    assert main(["--checkpoint", str(tmp_path), "--max_batch", "0"]) == 2
    assert "--max_batch must be >= 1" in capsys.readouterr().err


def test_a_prompt_the_policy_refuses_is_a_400_and_spares_the_rest_of_its_batch(demo, server, local_answers,
                                                                                monkeypatch):
    """The policy's own prompt check (`ChainGenerator.checked_prompt_ids`: a prompt past the
    model's context) runs per request, before the batch."""
    _, examples = demo
    generator = server.policy.generator

    def checked_prompt_ids(instructions, prefixes, max_new_tokens=None):
        if any("too long" in instruction for instruction in instructions):
            raise ValueError("instruction makes a 9999-token prompt that passes the model's context")
        return generator.prompt_ids(instructions, prefixes)

    monkeypatch.setattr(generator, "checked_prompt_ids", checked_prompt_ids, raising=False)
    client = PolicyClient(server.url, encoding="raw")
    with pytest.raises(PolicyServerError, match=r"refused items \[0\]: ValueError: .*passes the model's context"
                       ) as caught:
        client.act_batch([e.image for e in examples], ["a too long task", examples[1].instruction],
                         ["t-refused", "t-spared"])
    refused, spared = caught.value.results
    assert refused["status"] == 400 and spared["chain_text"] == local_answers[1].chain_text
    assert server.pool.step_index("t-spared") == 1 and server.pool.step_index("t-refused") == 0
    with pytest.raises(PolicyServerError, match="400.*passes the model's context"):
        client.act(examples[0].image, "a too long task")


def test_only_act_opens_sessions_live_ones_are_never_evicted_and_tokens_scope_them(demo, policy):
    _, examples = demo
    image, instruction = examples[0].image, examples[0].instruction
    server = PolicyServer(policy, "127.0.0.1", 0, token="t-one,t-two", batch_window_s=0.0, max_sessions=2,
                          session_idle_s=60.0).start()
    try:
        one, two = (PolicyClient(server.url, token=t, session="robot-1", encoding="raw") for t in ("t-one", "t-two"))
        assert one.act(image, instruction)["action_valid"]
        # 10k unknown ids: no slot made, the live robot untouched
        answer = one.reset(sessions=[f"ghost-{i}" for i in range(2)])
        assert answer["unknown"] == ["ghost-0", "ghost-1"] and len(server.pool) == 1
        with pytest.raises(PolicyServerError, match="400.*more than the server's --max_sessions"):
            one.reset(sessions=[f"ghost-{i}" for i in range(10_000)])
        with pytest.raises(PolicyServerError, match="404.*session 'ghost-0' is not open: /act starts a session"):
            one.correct(examples[0].chain, hold_steps=1, session="ghost-0")
        assert two.act(image, instruction)["action_valid"]  # the same id under another token: its own episode
        assert server.pool.step_index((0, "robot-1")) == 1 and server.pool.step_index((1, "robot-1")) == 1
        with pytest.raises(PolicyServerError, match=r"503.*all 2 sessions are live.*retry in") as full:
            one.act(image, instruction, session="robot-3")
        assert full.value.status == 503 and len(server.pool) == 2
        status, reply = raw_exchange(server.port, post("/act", b"", "Authorization: Bearer t-one\r\n"))
        assert status == 400  # (an empty body; the 503 itself carries a hint, checked below)
        now = time.monotonic()
        server.pool._clock = lambda: now + 61.0  # robot-1 of t-one is now idle past the timeout
        two.act(image, instruction)  # t-two's robot-1 stays live
        assert one.act(image, instruction, session="robot-3")["action_valid"]
        assert (0, "robot-1") not in server.pool and server.pool.evicted == 1
    finally:
        server.close()


def test_every_answer_is_json_and_the_auth_scheme_is_case_insensitive(policy):
    server = PolicyServer(policy, "127.0.0.1", 0, token="s3cret").start()
    try:
        for scheme in ("bearer", "BEARER", "Bearer"):
            status, reply = raw_exchange(server.port, f"GET /health HTTP/1.1\r\nHost: x\r\nAuthorization: {scheme} "
                                                      "s3cret\r\n\r\n".encode())
            assert status == 200 and reply["auth"] is True, (scheme, reply)
        auth = "Authorization: Bearer s3cret\r\n"
        status, reply = raw_exchange(server.port, f"PUT /act HTTP/1.1\r\nHost: x\r\n{auth}Content-Length: 0\r\n\r\n"
                                     .encode())
        assert status == 405 and "PUT is not served" in reply["error"]
        status, reply = raw_exchange(server.port, b"BREW /act HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 501 and "answers GET /health" in reply["error"]
        status, reply = raw_exchange(server.port, post("/act", b'{"instruction": "pick"}', auth))
        assert status == 400 and "plain JSON is not the wire format" in reply["error"]
        assert "4-byte big-endian length" in reply["error"]
        full = PolicyServer(policy, "127.0.0.1", 0, max_sessions=1, session_idle_s=60.0)
        full.pool.admit("someone")
        error = None
        try:
            full._run_steps([type("R", (), {"session": "newcomer"})()])
        except Exception as raised:  # noqa: BLE001
            error = raised
        assert error.status == 503 and error.body()["retry_after_s"] > 0
        full.httpd.server_close()
    finally:
        server.close()


def test_a_port_in_use_is_refused_before_the_checkpoint_loads(demo, capsys, monkeypatch):
    from ecot_jax import error_boundary

    monkeypatch.delenv(error_boundary.DEBUG_ENV, raising=False)
    directory, _ = demo
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        monkeypatch.setattr("ecot_jax.inference.server.load_policy",
                            lambda *a, **k: pytest.fail("loaded the checkpoint before checking the port"))
        assert main(["--checkpoint", str(directory), "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"error: cannot listen on 127.0.0.1:{port}" in err and "--port" in err and "Traceback" not in err
