"""Labelling backends: the OpenAI-compatible HTTP chat model against a local fake server, and
the transformers backends on tiny random models of the real architectures (shapes and plumbing
only: random weights detect and say nothing meaningful)."""

import http.server
import json
import threading

import numpy as np
import pytest

from ecot_jax.labeling.backends.http import BackendError, OpenAIChatModel
from ecot_jax.labeling.reasoning import write_reasoning

IMAGE = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)


@pytest.fixture
def fake_server():
    """Replies with queued bodies (status, json-or-bytes); records the requests it got."""
    state = {"replies": [], "requests": []}

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            body = self.rfile.read(int(self.headers["Content-Length"]))
            state["requests"].append((self.path, dict(self.headers), json.loads(body)))
            status, payload = state["replies"].pop(0)
            data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
            self.send_response(status)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    state["url"] = f"http://127.0.0.1:{server.server_address[1]}/v1"
    yield state
    server.shutdown()


def _message(text):
    return {"choices": [{"message": {"role": "assistant", "content": text}}]}


def test_openai_chat_continues_a_truncated_reply(fake_server, monkeypatch):
    monkeypatch.setenv("TEST_KEY", "secret")
    line = ('7: <task>T</task><plan>P</plan><subtask>S</subtask><subtask_reason>R</subtask_reason>'
            '<move>stop</move><move_reason>M</move_reason>')
    fake_server["replies"] += [(200, _message(line[:40])), (503, b"busy"), (200, _message(line[40:] + " FINISHED"))]
    chat = OpenAIChatModel(fake_server["url"], model="m", key_env="TEST_KEY", backoff_s=0.01)
    steps, report = write_reasoning(chat, "stop", {7: "stop"})
    assert steps["7"]["move_reason"] == "M" and report["continuations"] == 1
    path, headers, body = fake_server["requests"][0]
    assert path == "/v1/chat/completions" and headers["Authorization"] == "Bearer secret"
    assert body["model"] == "m" and body["messages"][0]["role"] == "user"
    continued = fake_server["requests"][-1][2]["messages"]
    assert [m["role"] for m in continued] == ["user", "assistant", "user"]


def test_openai_chat_names_bad_replies(fake_server):
    chat = OpenAIChatModel(fake_server["url"], retries=0)
    fake_server["replies"] += [(200, {"unexpected": 1})]
    with pytest.raises(BackendError, match="no choices"):
        chat.chat([{"role": "user", "content": "x"}])
    fake_server["replies"] += [(400, b"bad request")]
    with pytest.raises(BackendError, match="HTTP 400"):
        chat.chat([{"role": "user", "content": "x"}])
    with pytest.raises(BackendError, match="unreachable"):
        OpenAIChatModel("http://127.0.0.1:9/v1", retries=0, timeout=2).chat([{"role": "user", "content": "x"}])


# ------------------------------------------------------------------------- transformers
@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory):
    pytest.importorskip("torch")
    return tmp_path_factory.mktemp("hf")


def _check_detections(found, phrases):
    for d in found:
        assert d.phrase in phrases or isinstance(d.phrase, str)
        assert len(d.box) == 4 and all(np.isfinite(d.box)) and 0.0 <= d.score <= 1.0


def test_owl_detectors_and_gripper_locator_load_and_run(hf_dir):
    from ecot_jax.labeling.backends import BoxGripperLocator, FrameContext
    from ecot_jax.labeling.backends.hf import OwlDetector
    from ecot_jax.testing.tiny_vision_models import save_tiny_owl

    for version in ("owlvit", "owlv2"):
        detector = OwlDetector(str(save_tiny_owl(hf_dir / version, version)), version=version, threshold=0.0)
        found = detector.detect(IMAGE, ["a red block", "the bowl"])
        assert len(found) == 16 and {d.phrase for d in found} <= {"a red block", "the bowl"}   # 4x4 patches
        _check_detections(found, ["a red block", "the bowl"])
    point = BoxGripperLocator(detector, threshold=0.0).locate(IMAGE, FrameContext("d", "f", "0", 0))
    assert point is not None and len(point) == 2


def test_sam_gripper_locator_refines_the_detector_box(hf_dir):
    from ecot_jax.labeling.backends import FrameContext
    from ecot_jax.labeling.backends.hf import OwlDetector, SamGripperLocator
    from ecot_jax.testing.tiny_vision_models import save_tiny_owl, save_tiny_sam

    owl, sam = save_tiny_owl(hf_dir / "owl_sam"), save_tiny_sam(hf_dir / "sam")
    locator = SamGripperLocator(OwlDetector(str(owl)), str(sam), threshold=0.0)
    point = locator.locate(IMAGE, FrameContext("d", "f", "0", 0))
    assert point is not None and -IMAGE.shape[1] / 16 <= point[0] < IMAGE.shape[1]


def test_grounding_dino_detector_loads_and_runs(hf_dir):
    from ecot_jax.labeling.backends.hf import GroundingDinoDetector
    from ecot_jax.testing.tiny_vision_models import save_tiny_grounding_dino

    path = save_tiny_grounding_dino(hf_dir / "gdino")
    assert len(GroundingDinoDetector(str(path), box_threshold=0.0, text_threshold=0.0)
               .detect(IMAGE, ["a red block", "the bowl"])) == 10        # num_queries
    assert GroundingDinoDetector(str(path)).box_threshold == 0.3        # the reference's defaults
    _check_detections(GroundingDinoDetector(str(path), box_threshold=0.0).detect(IMAGE, ["a red block"]), [])


def test_vlm_and_causal_lm_backends_generate_text(hf_dir, tiny_tokenizer_dir):
    from ecot_jax.labeling.backends.hf import TransformersChatModel, TransformersDescriber
    from ecot_jax.testing.tiny_vision_models import save_tiny_blip, save_tiny_llama

    describer = TransformersDescriber(str(save_tiny_blip(hf_dir / "blip")), max_new_tokens=4)
    assert isinstance(describer.describe(IMAGE, "the robot task is"), str)
    chat = TransformersChatModel(str(save_tiny_llama(hf_dir / "llama", tiny_tokenizer_dir)), max_new_tokens=5)
    reply = chat.chat([{"role": "user", "content": "describe the scene"}])
    assert isinstance(reply, str) and len(chat.tokenizer(reply)["input_ids"]) <= 8
    # A random model writes no tagged steps: every step is recorded as missing, nothing crashes.
    from ecot_jax.labeling.reasoning import ReasoningSettings

    steps, report = write_reasoning(chat, "lift", {1: "stop"}, settings=ReasoningSettings(max_continuations=1, retries=0))
    assert steps == {} and report["missing_steps"] == [1] and report["continuations"] <= 1


def test_missing_torch_names_the_extra(monkeypatch):
    import sys

    from ecot_jax.labeling.backends import hf
    from ecot_jax.labeling.errors import MissingDependencyError

    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(MissingDependencyError, match=r"pip install -e '\.\[label\]'"):
        hf._torch()
