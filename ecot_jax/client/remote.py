"""`RemotePolicy`: the closed loop's `BatchPolicy` backed by a policy server over HTTP.

Env slot `i` is the server session `<prefix>-<i>` (the prefix is random per `RemotePolicy`, so two
runtimes on one server never share episodes); each `act` is one `/act_batch` request, which the
server runs as one batched generator call.

    policy = RemotePolicy("http://gpu-box:8000", token=os.environ["ECOT_SERVER_TOKEN"])
    policy.reset([0, 1])
    acts = policy.act([0, 1], [obs_0, obs_1])         # list[PolicyAct]
"""

from __future__ import annotations

import uuid
from typing import Sequence

from ecot_jax.client.http import PolicyClient
from ecot_jax.client.protocols import Observation, PolicyAct


class RemotePolicy:
    def __init__(self, server: str | PolicyClient, *, session_prefix: str | None = None, **client_options):
        self.client = server if isinstance(server, PolicyClient) else PolicyClient(server, **client_options)
        self.session_prefix = session_prefix or f"remote-{uuid.uuid4().hex[:12]}"

    def session(self, slot: int) -> str:
        return f"{self.session_prefix}-{int(slot)}"

    def reset(self, slots: Sequence[int]) -> None:
        if len(slots):
            self.client.reset(sessions=[self.session(s) for s in slots])

    def act(self, slots: Sequence[int], observations: Sequence[Observation]) -> list[PolicyAct]:
        if len(slots) != len(observations):
            raise ValueError(f"RemotePolicy.act: {len(slots)} slots but {len(observations)} observations")
        if not len(slots):
            return []
        replies = self.client.act_batch([o.image_0 for o in observations], [o.instruction for o in observations],
                                        [self.session(s) for s in slots])
        return [PolicyAct(action=r["action"], chain_text=r["chain_text"], action_valid=bool(r["action_valid"]),
                          tokens=int(r["timings"].get("tokens", 0)),
                          timings=dict(r["timings"], batch_size=r.get("batch_size", 0))) for r in replies]
