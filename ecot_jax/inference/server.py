"""An HTTP policy server (stdlib `http.server`), so a robot or simulator in another process can act.

Wire format of every POST body: a 4-byte big-endian length, that many bytes of UTF-8 JSON, then
(for `/act`) the image bytes: PNG (`"encoding": "png"`) or raw `uint8[H, W, 3]` (`"encoding": "raw"`
with `"shape"`). Responses are JSON. Endpoints:

    GET  /health                      {"unnorm_key", "reuse", "chain_layout", "steps"}
    POST /act      {"instruction", "image": {"encoding", "shape"?}} + image bytes
                   -> {"action", "normalized_action", "action_valid", "chain_text", "parsed", "source", "timings"}
    POST /reset    {}                 new episode
    POST /correct  {"text", "hold_steps", "scope"}

Requests are served one at a time (the policy is stateful). Run it with

    python -m ecot_jax.inference.server --checkpoint ckpt/ecot-bridge --unnorm_key bridge_orig --port 8000

and talk to it with `ecot_jax.inference.client.PolicyClient("http://127.0.0.1:8000")`.
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import sys
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
from PIL import Image

from ecot_jax.inference.policy import ECoTPolicy, PolicyOutput
from ecot_jax.inference.reuse import Async, EveryStep, Freeze

MAX_BODY_BYTES = 64 << 20


def pack_body(header: dict, payload: bytes = b"") -> bytes:
    data = json.dumps(header).encode()
    return struct.pack(">I", len(data)) + data + payload


def unpack_body(body: bytes) -> tuple[dict, bytes]:
    if len(body) < 4:
        raise ValueError("request body is shorter than its 4-byte JSON length prefix")
    (length,) = struct.unpack(">I", body[:4])
    if 4 + length > len(body):
        raise ValueError(f"request body announces {length} bytes of JSON but holds only {len(body) - 4}")
    return json.loads(body[4:4 + length].decode()), body[4 + length:]


def decode_image(spec: dict, payload: bytes) -> np.ndarray:
    """`uint8[H, W, 3]` from the request's image spec and bytes."""
    encoding = spec.get("encoding")
    if encoding == "png":
        return np.asarray(Image.open(io.BytesIO(payload)).convert("RGB"))
    if encoding == "raw":
        shape = tuple(spec.get("shape", ()))
        if len(shape) != 3 or shape[2] != 3 or int(np.prod(shape)) != len(payload):
            raise ValueError(f"raw image: shape {list(shape)} does not describe {len(payload)} bytes of uint8[H, W, 3]")
        return np.frombuffer(payload, np.uint8).reshape(shape)
    raise ValueError(f"image encoding {encoding!r} is not 'png' or 'raw'")


def output_json(out: PolicyOutput) -> dict:
    parsed = out.parsed
    return {
        "action": out.action.tolist(), "normalized_action": out.normalized_action.tolist(),
        "action_ids": out.action_ids.tolist(), "action_valid": out.action_valid,
        "chain_text": out.chain_text, "source": out.source, "timings": out.timings,
        "parsed": {"task": parsed.task, "plan": parsed.plan, "subtask_reason": parsed.subtask_reason,
                   "subtask": parsed.subtask, "move_reason": parsed.move_reason, "move": parsed.move,
                   "objects": [[name, list(box)] for name, box in parsed.objects or []],
                   "gripper": [list(p) for p in parsed.gripper or []]},
        "problems": list(out.generation.problems),
    }


class PolicyServer:
    """Serves one `ECoTPolicy` over HTTP on `host:port` (port 0 picks a free one)."""

    def __init__(self, policy: ECoTPolicy, host: str = "127.0.0.1", port: int = 0):
        self.policy = policy
        self.requests_served = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format, *args):  # quiet: a robot loop calls this many times a second
                pass

            def _reply(self, status: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)
                server.requests_served += 1

            def do_GET(self):
                if self.path != "/health":
                    return self._reply(404, {"error": f"unknown path {self.path}; GET /health"})
                self._reply(200, server.health())

            def do_POST(self):
                try:
                    length = int(self.headers.get("Content-Length", "0"))
                    if length > MAX_BODY_BYTES:
                        raise ValueError(f"request of {length} bytes exceeds the {MAX_BODY_BYTES}-byte limit")
                    header, payload = unpack_body(self.rfile.read(length))
                    routes = {"/act": server.act, "/reset": server.reset, "/correct": server.correct}
                    if self.path not in routes:
                        return self._reply(404, {"error": f"unknown path {self.path}; POST one of {sorted(routes)}"})
                    self._reply(200, routes[self.path](header, payload))
                except (ValueError, KeyError, TypeError) as error:
                    self._reply(400, {"error": f"{type(error).__name__}: {error}"})
                except Exception as error:  # the policy failed: tell the robot instead of dropping the line
                    self._reply(500, {"error": f"{type(error).__name__}: {error}"})

        self.httpd = HTTPServer((host, port), Handler)
        self.host, self.port = self.httpd.server_address[:2]
        self._thread: threading.Thread | None = None
        self._forever = False

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # -- endpoint logic ---------------------------------------------------------------------------
    def health(self) -> dict:
        p = self.policy
        return {"unnorm_key": p.unnorm_key, "reuse": repr(p.reuse), "chain_layout": p.generator.chain_layout,
                "steps": p.step_index}

    def act(self, header: dict, payload: bytes) -> dict:
        if "instruction" not in header or "image" not in header:
            raise KeyError(f"/act needs 'instruction' and 'image' in its JSON, got {sorted(header)}")
        image = decode_image(header["image"], payload)
        return output_json(self.policy.step(image, str(header["instruction"])))

    def reset(self, header: dict, payload: bytes) -> dict:
        self.policy.reset()
        return {"ok": True}

    def correct(self, header: dict, payload: bytes) -> dict:
        self.policy.correct(header["text"], hold_steps=int(header["hold_steps"]), scope=header.get("scope", "chain"))
        return {"ok": True}

    # -- running ----------------------------------------------------------------------------------
    def serve(self, max_requests: int | None = None) -> None:
        """Serve until `max_requests` were answered (forever when None)."""
        if max_requests is None:
            self._forever = True
            self.httpd.serve_forever()
            return
        while self.requests_served < max_requests:
            self.httpd.handle_request()

    def start(self, max_requests: int | None = None) -> "PolicyServer":
        """Serve in a background thread."""
        self._thread = threading.Thread(target=self.serve, args=(max_requests,), daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving (a bounded `serve` stops by itself after its last request) and free the port."""
        if self._forever:
            self.httpd.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.httpd.server_close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ecot_jax.inference.server", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="checkpoint directory (ours or imported)")
    parser.add_argument("--unnorm_key", default=None, help="dataset whose statistics un-normalise actions")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--reuse", choices=("every_step", "freeze", "async"), default="every_step")
    parser.add_argument("--freeze_every", type=int, default=5, help="steps between full chains with --reuse freeze")
    parser.add_argument("--max_new_tokens", type=int, default=None)
    parser.add_argument("--dtype", default=None, help="compute dtype override, e.g. float32 on CPU")
    args = parser.parse_args(argv)
    reuse = {"every_step": EveryStep(), "freeze": Freeze(args.freeze_every), "async": Async()}[args.reuse]
    policy = ECoTPolicy.from_checkpoint(args.checkpoint, unnorm_key=args.unnorm_key, reuse=reuse,
                                        max_new_tokens=args.max_new_tokens, dtype=args.dtype)
    server = PolicyServer(policy, args.host, args.port)
    print(f"serving {args.checkpoint} (unnorm_key={policy.unnorm_key}) on {server.url}", file=sys.stderr)
    try:
        server.serve()
    except KeyboardInterrupt:
        pass
    finally:
        policy.close()
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
