"""A small openpi-protocol client (what `rmuscle record --policy ws://…` and the demo use).

Same wire as openpi-client's `WebsocketClientPolicy`: metadata frame first, one binary msgpack
frame per `infer`, a text frame means an error.
"""

from __future__ import annotations

from runtime import codec
from runtime.errors import BadInputError
from runtime.observation import Observation


class RemotePolicyError(RuntimeError):
    """The server answered a request with an error frame."""


class WebsocketPolicy:
    name = "remote"

    def __init__(self, uri: str, api_key: str | None = None, open_timeout: float = 10.0):
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._ws = connect(uri, compression=None, max_size=None, additional_headers=headers,
                               open_timeout=open_timeout)
        except (OSError, TimeoutError) as exc:
            raise BadInputError(f"cannot reach a policy server at {uri} ({exc}); start one with `rmuscle serve`") from exc
        self.metadata = codec.unpackb(self._ws.recv())
        self._next_is_start = True

    def infer(self, obs: Observation | dict) -> dict:
        wire = dict(obs.to_wire() if isinstance(obs, Observation) else obs)
        if self._next_is_start:
            wire["episode_start"] = True
            self._next_is_start = False
        self._ws.send(codec.packb(wire))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise RemotePolicyError(reply)
        return codec.unpackb(reply)

    def end_episode(self, success: bool) -> dict:
        """Report the episode's outcome (a request holding only `episode_end`) → the server's acknowledgement."""
        self._ws.send(codec.packb({"episode_end": {"success": bool(success)}}))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise RemotePolicyError(reply)
        self._next_is_start = True
        return codec.unpackb(reply)

    def reset(self) -> None:
        """Tell the server a new episode starts (an extra key openpi servers ignore)."""
        self._next_is_start = True

    def close(self) -> None:
        self._ws.close()
