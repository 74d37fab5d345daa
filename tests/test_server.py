"""The policy server and client over real HTTP on 127.0.0.1, a bounded number of requests."""

import numpy as np
import pytest

from ecot_jax.inference.client import PolicyClient, PolicyServerError
from ecot_jax.inference.policy import ECoTPolicy
from ecot_jax.testing.random_checkpoint import demo_checkpoint
from ecot_jax.inference.server import PolicyServer, decode_image, pack_body, unpack_body


def test_wire_format_round_trips():
    header, payload = unpack_body(pack_body({"a": 1}, b"xyz"))
    assert header == {"a": 1} and payload == b"xyz"
    image = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(decode_image({"encoding": "raw", "shape": [2, 3, 3]}, image.tobytes()), image)
    with pytest.raises(ValueError, match="does not describe 17 bytes"):
        decode_image({"encoding": "raw", "shape": [2, 3, 3]}, image.tobytes()[:17])
    with pytest.raises(ValueError, match="announces 100 bytes"):
        unpack_body(b"\x00\x00\x00\x64{}")


def test_client_gets_the_same_answer_as_the_local_policy():
    directory, examples = demo_checkpoint()
    policy = ECoTPolicy.from_checkpoint(directory, unnorm_key="bridge_orig", max_new_tokens=160)
    example = examples[0]
    local = policy.step(example.image, example.instruction)
    policy.reset()
    server = PolicyServer(policy, "127.0.0.1", 0).start(max_requests=7)
    try:
        png = PolicyClient(server.url)
        raw = PolicyClient(server.url, encoding="raw")
        assert png.health()["unnorm_key"] == "bridge_orig"                            # 1
        reply = png.act(example.image, example.instruction)                           # 2
        assert reply["chain_text"] == local.chain_text == example.chain
        np.testing.assert_array_equal(reply["action"], local.action)
        assert reply["action_valid"] and reply["parsed"]["move"] == "move left"
        assert reply["parsed"]["objects"][0] == ["the cup", [1, 2, 3, 4]]
        np.testing.assert_array_equal(raw.act(example.image, example.instruction)["action"], local.action)  # 3
        edited = example.chain.replace("move left", "move right")
        assert png.correct(edited, hold_steps=1, scope="chain")["ok"]                  # 4
        corrected = png.act(example.image, example.instruction)                       # 5
        assert corrected["source"] == "corrected" and corrected["parsed"]["move"] == "move right"
        with pytest.raises(PolicyServerError, match="400.*needs 'instruction' and 'image'"):
            png._request("/act", pack_body({"instruction": "x"}))                     # 6
        assert png.reset()["ok"] and policy.step_index == 0                           # 7
    finally:
        server.close()
    assert server.requests_served == 7
