"""A small client of `ecot_jax.inference.server` (stdlib only, so a robot process needs nothing else).

>>> client = PolicyClient("http://127.0.0.1:8000")
>>> reply = client.act(image, "put the carrot on the plate")     # image: uint8[H, W, 3]
>>> reply["action"].shape, reply["chain_text"][:5]
((7,), 'TASK:')
"""

from __future__ import annotations

import io
import json
import urllib.error
import urllib.request

import numpy as np
from PIL import Image

from ecot_jax.inference.server import pack_body


class PolicyServerError(RuntimeError):
    pass


class PolicyClient:
    def __init__(self, url: str, *, timeout_s: float = 600.0, encoding: str = "png"):
        if encoding not in ("png", "raw"):
            raise ValueError(f"PolicyClient: encoding {encoding!r} is not 'png' or 'raw'")
        self.url, self.timeout_s, self.encoding = url.rstrip("/"), timeout_s, encoding

    def _request(self, path: str, body: bytes | None = None) -> dict:
        request = urllib.request.Request(self.url + path, data=body, method="GET" if body is None else "POST",
                                         headers={"Content-Type": "application/octet-stream"})
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                return json.loads(response.read().decode())
        except urllib.error.HTTPError as error:
            detail = error.read().decode(errors="replace")
            raise PolicyServerError(f"{self.url}{path} answered {error.code}: {detail}") from None

    def health(self) -> dict:
        return self._request("/health")

    def act(self, image: np.ndarray, instruction: str) -> dict:
        """The server's reply, with `action` and `normalized_action` as f32[7] arrays."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"PolicyClient.act: image must be uint8[H, W, 3], got {image.dtype}{list(image.shape)}")
        if self.encoding == "png":
            buffer = io.BytesIO()
            Image.fromarray(image).save(buffer, format="PNG")
            spec, payload = {"encoding": "png"}, buffer.getvalue()
        else:
            spec, payload = {"encoding": "raw", "shape": list(image.shape)}, np.ascontiguousarray(image).tobytes()
        reply = self._request("/act", pack_body({"instruction": instruction, "image": spec}, payload))
        for key in ("action", "normalized_action"):
            reply[key] = np.asarray(reply[key], np.float32)
        return reply

    def reset(self) -> dict:
        return self._request("/reset", pack_body({}))

    def correct(self, text: str, *, hold_steps: int, scope: str = "chain") -> dict:
        return self._request("/correct", pack_body({"text": text, "hold_steps": hold_steps, "scope": scope}))
