"""The `town serve` proxy: one session per client connection, each with its own upstream connection.

The rules are in `town_cli.serve`'s docstring. Everything runs on one event loop; only the gate's
resolution runs in a worker thread (one, so routes are resolved, numbered and written in order).
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import itertools
import signal
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.http11 import Request, Response

from schema.errors import DataError, TownError, UsageError
from schema.hashing import sha256_bytes
from town_cli.openpi_wire import MapFrame, WireError, action_chunk, unpackb
from town_cli.openpi_wire import packb as pack
from town_cli.serve_trace import OPENED_BY_CONTROL, OPENED_BY_PROMPT, ServeEpisode, ServeRecorder
from town_core.inputs import MAX_INSTRUCTION_CHARS
from town_core.interface import Resolution, TownInterface
from town_core.wrap import observation_proprio, observation_sha256

CONTROL_KEY, PROMPT_KEY = "__town__", "prompt"
# RFC 6455 close codes: the client broke the protocol's rules; the server failed (openpi's, with the traceback).
CLOSE_POLICY, CLOSE_ERROR = 1008, 1011
# A client's episode id becomes the route's input id and every step's episode id: a name, not a payload.
MAX_EPISODE_ID_CHARS = 256


class UpstreamError(TownError):
    """The upstream policy server cannot be reached, or does not speak openpi's protocol."""

    def __init__(self, message: str, status: int | None = None) -> None:
        # The HTTP status the upstream refused the handshake with, if it did.
        self.status = status
        super().__init__(message)


class UpstreamAuthError(UpstreamError):
    """The upstream refused a connection without its client's credentials (HTTP 401 or 403)."""


def _reason(text: str) -> str:
    """A close reason: at most 123 bytes of UTF-8 (RFC 6455), cut at a character boundary."""
    return text.encode("utf-8")[:120].decode("utf-8", "ignore")


async def _open_upstream(url: str, timeout: float, authorization: str | None) -> tuple[ClientConnection, bytes]:
    """A connection to the upstream as openpi's client opens one, and its metadata frame."""
    headers = {"Authorization": authorization} if authorization is not None else None
    try:
        upstream = await connect(url, compression=None, max_size=None, additional_headers=headers,
                                 open_timeout=timeout)  # fmt: skip
    except InvalidStatus as err:
        status = err.response.status_code
        kind = UpstreamAuthError if status in (401, 403) else UpstreamError
        raise kind(f"{url} refused the connection: HTTP {status}", status) from None
    except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as err:
        raise UpstreamError(f"cannot connect to {url}: {type(err).__name__}: {err}") from None
    try:
        metadata = await asyncio.wait_for(upstream.recv(), timeout)
    except (ConnectionClosed, TimeoutError) as err:
        await upstream.close()
        raise UpstreamError(f"{url} sent no metadata frame: {type(err).__name__}: {err}") from None
    if not isinstance(metadata, bytes):
        await upstream.close()
        raise UpstreamError(f"{url} sent a text frame where openpi sends its metadata: {metadata[:200]!r}")
    return upstream, metadata


async def probe_upstream(url: str, *, timeout: float) -> bytes:
    """The upstream's metadata frame, read on a connection of its own; `UpstreamError` when it has none."""
    upstream, metadata = await _open_upstream(url, timeout, None)
    await upstream.close()
    try:
        MapFrame.parse(metadata)
    except WireError as err:
        raise UpstreamError(f"{url}: its metadata frame is not an openpi map: {err}") from None
    return metadata


class Proxy:
    """The listening proxy: its gate, its trace, and the upstream it forwards to."""

    def __init__(self, town: TownInterface, make_recorder: Callable[[], ServeRecorder], upstream: str, *,
                 pinned_metadata: str | None, timeout: float) -> None:  # fmt: skip
        self.town, self.upstream, self.timeout = town, upstream, timeout
        self._make_recorder = make_recorder
        self.recorder: ServeRecorder | None = None
        # The SHA-256 of the upstream's metadata at start: every connection's must be the same (None: the
        # upstream wants a client's key, so the first connection's pins it).
        self.pinned = pinned_metadata
        self.requests = 0
        self.stopping = False
        self._numbers = itertools.count(1)
        self._gate = ThreadPoolExecutor(max_workers=1, thread_name_prefix="town-gate")
        # Upstream connections opened during a client's handshake, by the client connection's id.
        self._pending: dict[int, tuple[ClientConnection, bytes]] = {}
        self.town_metadata = {"run_id": town.run_id, "profile": town.config.profile, "method": town.config.method,
                              "renderer": town.config.renderer, "memory_sha256": town.memory.sha256}  # fmt: skip

    async def serve(self, host: str, port: int, *, ready: Callable[[int], None] | None = None,
                    signals: bool = True) -> None:  # fmt: skip
        """Listen on `host:port` until SIGINT or SIGTERM (with `signals`) or `stop()`; `ready(port)` once
        listening; `UsageError` when the port cannot be bound (nothing is written then)."""
        try:
            server = await serve(self._session, host, port, compression=None, max_size=None,
                                 process_request=self._handshake, process_response=self._handshake_done)  # fmt: skip
        except OSError as err:
            raise UsageError(f"--host {host} --port {port}: cannot listen: {err.strerror or err}") from None
        self.recorder = self._make_recorder()
        bound = next(iter(server.sockets)).getsockname()[1]
        print(f"town serve: listening on ws://{host}:{bound}, upstream {self.upstream}; trace "
              f"{self.recorder.path}", flush=True)  # fmt: skip
        if ready is not None:
            ready(bound)
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        if signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._loop.add_signal_handler(sig, self._stop.set)
        try:
            await self._stop.wait()
        finally:
            self.stopping = True
            server.close()  # every connection closes (1001): each session ends its episode as "shutdown"
            await server.wait_closed()
            self._gate.shutdown()

    def stop(self) -> None:
        """Stop serving; callable from any thread."""
        self._loop.call_soon_threadsafe(self._stop.set)

    async def resolve(self, instruction: str, episode_id: str) -> Resolution:
        """The gate's route for one episode, resolved in the gate's worker thread."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._gate, lambda: self.town.resolve(instruction, input_id=episode_id))

    async def _handshake(self, connection: ServerConnection, request: Request) -> Response | None:
        """Before the client's handshake completes: `GET /healthz` (200, as openpi's server answers it),
        else the upstream connection, opened with the client's `Authorization` header. An upstream that
        refuses the handshake has the client refused with its status; one that cannot be reached, with 502."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return None  # not a handshake: websockets refuses it (426) without an upstream to open
        try:
            self._pending[id(connection)] = await _open_upstream(self.upstream, self.timeout,
                                                                 request.headers.get("Authorization"))  # fmt: skip
        except UpstreamError as err:
            status = err.status if err.status is not None else http.HTTPStatus.BAD_GATEWAY
            return connection.respond(status, f"town serve: upstream error: {err}\n")
        return None

    async def _handshake_done(self, connection: ServerConnection, request: Request, response: Response) -> None:
        """A handshake that failed after the upstream was opened for it: close that upstream connection."""
        if response.status_code != http.HTTPStatus.SWITCHING_PROTOCOLS:
            pending = self._pending.pop(id(connection), None)
            if pending is not None:
                await pending[0].close()

    async def _session(self, client: ServerConnection) -> None:
        assert self.recorder is not None
        number = next(self._numbers)
        upstream, metadata = self._pending.pop(id(client))
        try:
            digest = sha256_bytes(metadata)
            if self.pinned is None:
                self.pinned = digest
            if digest != self.pinned:
                message = (f"town serve: the upstream's metadata changed since the proxy started (SHA-256 "
                           f"{digest[:12]}..., pinned {self.pinned[:12]}...): it serves another policy; restart the "
                           "proxy")  # fmt: skip
                _log(f"connection {number}", message)
                await _refuse(client, message, CLOSE_ERROR)
                return
            try:
                forwarded = MapFrame.parse(metadata).extended({"town": self.town_metadata})
            except WireError as err:
                await _refuse(client, f"town serve: the upstream's metadata is not an openpi map: {err}", CLOSE_ERROR)
                return
            try:
                await client.send(forwarded)
            except ConnectionClosed:  # gone before its first frame
                return
            await Session(self, self.recorder, number, client, upstream, digest).run()
        finally:
            await upstream.close()


async def _refuse(connection: ServerConnection, message: str, code: int) -> None:
    """openpi's way of failing: the reason as a text frame, then the close code."""
    try:
        await connection.send(message)
        await connection.close(code, _reason(message))
    except ConnectionClosed:
        pass


def _log(where: str, message: str) -> None:
    """One line on stderr, `town serve: WHERE: MESSAGE` (a client's frame may be huge: the line is not)."""
    line = "town serve: " + where + ": " + " ".join(message.removeprefix("town serve: ").split())
    print(line if len(line) <= 300 else line[:297] + "...", file=sys.stderr, flush=True)


def _text(value: Any, what: str, limit: int = MAX_INSTRUCTION_CHARS) -> str | None:
    """A client's string field (None when absent); `DataError` for another type or more than `limit` characters."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise DataError(f"{what} must be a string, got {type(value).__name__}")
    if len(value) > limit:
        raise DataError(f"{what} is {len(value)} characters long; the limit is {limit}")
    return value


class Session:
    """One client connection: its episodes, relayed request by request."""

    def __init__(self, proxy: Proxy, recorder: ServeRecorder, number: int, client: ServerConnection,
                 upstream: ClientConnection, metadata_sha256: str) -> None:  # fmt: skip
        self.proxy, self.recorder, self.number = proxy, recorder, number
        self.client, self.upstream, self.metadata_sha256 = client, upstream, metadata_sha256
        self.episode: ServeEpisode | None = None
        self._episodes = itertools.count(1)

    async def run(self) -> None:
        """Relay until either side closes; the open episode is then closed with the reason."""
        closed_by, success = "disconnect", None
        try:
            while True:
                try:
                    data = await self.client.recv()
                except ConnectionClosed as closed:
                    # The client's close (or a dropped connection) ends its episode; the proxy's own at shutdown.
                    client_first = closed.rcvd_then_sent or closed.rcvd is None
                    closed_by = "shutdown" if self.proxy.stopping and not client_first else "disconnect"
                    return
                try:
                    outcome = await self._frame(data)
                except ConnectionClosed:  # the client left while the proxy answered it (upstream errors are handled)
                    closed_by = "disconnect"
                    return
                if outcome is not None:
                    closed_by, success = outcome
                    return
        finally:
            self._close(closed_by, success)

    # -- episodes -------------------------------------------------------------------------------

    def _open(self, episode_id: str | None, opened_by: str) -> str | None:
        """Open an episode; the reason it cannot be opened, or None."""
        if episode_id is None:  # the connection's next number (one a client chose itself is skipped)
            name = f"c{self.number:04d}-e{next(self._episodes):04d}"
            while not self.recorder.reserve(name):
                name = f"c{self.number:04d}-e{next(self._episodes):04d}"
        elif not episode_id or not self.recorder.reserve(episode_id):
            return f"episode id {episode_id!r} is empty or already used in this run"
        else:
            name = episode_id
        self.episode = ServeEpisode(name, self.number, opened_by, metadata_sha256=self.metadata_sha256)
        return None

    def _close(self, closed_by: str, success: bool | None) -> None:
        episode, self.episode = self.episode, None
        if episode is not None and self.recorder.finish(episode, closed_by=closed_by, success=success) is not None:
            state = episode.resolution.state if episode.resolution is not None else "-"
            print(f"town serve: episode {episode.episode_id} ({episode.opened_by} .. {closed_by}): {episode.steps} "
                  f"steps, route {state}", file=sys.stderr, flush=True)  # fmt: skip

    async def _resolve(self, episode: ServeEpisode, instruction: str) -> None:
        episode.instruction = instruction
        resolution = await self.proxy.resolve(instruction, episode.episode_id)
        # No await between the worker's result and the write: routes go into the trace in resolution order.
        self.recorder.route(episode, resolution)

    # -- frames ---------------------------------------------------------------------------------

    async def _frame(self, data: str | bytes) -> tuple[str, bool | None] | None:
        """Handle one client frame; (closed_by, success) when the connection is to end."""
        if isinstance(data, str):
            return await self._fail("town serve: a text frame: openpi clients send binary msgpack frames", CLOSE_POLICY)
        try:
            frame = MapFrame.parse(data)
            if CONTROL_KEY in frame.spans:
                return await self._control(frame)
            observation = frame.decoded()
            instruction = _text(observation.get(PROMPT_KEY), "'prompt'")
        except (WireError, DataError) as err:
            return await self._fail(f"town serve: bad frame: {err}", CLOSE_POLICY)
        if instruction is None:
            return await self._fail("town serve: the observation has no 'prompt': the gate resolves the instruction "
                                    "it carries", CLOSE_POLICY)  # fmt: skip
        episode = self.episode
        if episode is not None and episode.instruction is not None and instruction != episode.instruction:
            if episode.opened_by == OPENED_BY_CONTROL:
                return await self._fail(f"town serve: episode {episode.episode_id}: the prompt changed within "
                                        "an episode opened by episode_start; send episode_end first",
                                        CLOSE_POLICY)  # fmt: skip
            self._close("prompt_change", None)
            episode = None
        if episode is None:
            problem = self._open(None, OPENED_BY_PROMPT)
            if problem is not None:
                return await self._fail(f"town serve: {problem}", CLOSE_POLICY)
            episode = self.episode
        assert episode is not None
        if episode.resolution is None:
            await self._resolve(episode, instruction)
        return await self._relay(episode, frame, observation)

    async def _relay(self, episode: ServeEpisode, frame: MapFrame,
                     observation: dict[Any, Any]) -> tuple[str, bool | None] | None:  # fmt: skip
        assert episode.resolution is not None
        try:
            await self.upstream.send(frame.replaced(PROMPT_KEY, episode.resolution.prompt))
            # Hashed while the upstream infers: the hash costs the client no time unless inference is quicker.
            state_sha256, proprio = observation_sha256(observation), observation_proprio(observation)
            reply = await self.upstream.recv()
        except ConnectionClosed as closed:
            return await self._fail(f"town serve: the upstream closed the connection ({closed})", CLOSE_ERROR,
                                    closed_by="upstream_error")  # fmt: skip
        if isinstance(reply, str):  # openpi's server error: the traceback, then close 1011; relayed the same way
            code, reason = await self._upstream_close()
            await _refuse_raw(self.client, reply, code, reason)
            return "upstream_error", False
        try:
            decoded = unpackb(reply)
            actions = decoded.get("actions") if isinstance(decoded, dict) else None
            if actions is None:
                raise DataError("the upstream's reply has no 'actions'")
            values, shape = action_chunk(actions)
            self.recorder.step(episode, values, shape, state_sha256=state_sha256, proprio=proprio)
        except (TownError, ValidationError) as err:  # ValidationError: a step the trace's model refuses
            # An action the trace cannot hold never reaches the robot.
            return await self._fail(f"town serve: upstream reply not relayed: {err}", CLOSE_ERROR,
                                    closed_by="upstream_error")  # fmt: skip
        self.proxy.requests += 1
        try:
            await self.client.send(reply)
        except ConnectionClosed:
            return "disconnect", None
        return None

    async def _upstream_close(self) -> tuple[int, str]:
        with contextlib.suppress(TimeoutError):  # a server that never closes: relay 1011 all the same
            await asyncio.wait_for(self.upstream.wait_closed(), self.proxy.timeout)
        return self.upstream.close_code or CLOSE_ERROR, self.upstream.close_reason or "Internal server error."

    async def _control(self, frame: MapFrame) -> tuple[str, bool | None] | None:
        fields = frame.decoded()
        verb = fields.get(CONTROL_KEY)
        if verb == "episode_start":
            # A bad field is a DataError: `_frame` refuses the frame (1008).
            episode_id = _text(fields.get("episode_id"), "episode_start's 'episode_id'", MAX_EPISODE_ID_CHARS)
            instruction = _text(fields.get(PROMPT_KEY), "episode_start's 'prompt'")
            if self.episode is not None:
                self._close("episode_start", None)
            problem = self._open(episode_id, OPENED_BY_CONTROL)
            if problem is not None:
                return await self._fail(f"town serve: {problem}", CLOSE_POLICY)
            assert self.episode is not None
            answer: dict[str, Any] = {CONTROL_KEY: "episode_start", "episode_id": self.episode.episode_id}
            if instruction is not None:
                await self._resolve(self.episode, instruction)
                assert self.episode.resolution is not None
                answer |= {"route_id": self.episode.resolution.route.route_id, "state": self.episode.resolution.state}
        elif verb == "episode_end":
            success = fields.get("success")
            if success is not None and not isinstance(success, bool):
                return await self._fail("town serve: episode_end's 'success' must be true, false or absent",
                                        CLOSE_POLICY)  # fmt: skip
            episode = self.episode
            steps = episode.steps if episode else 0
            # The outcome as recorded: an episode in which no step ran is not judged (`ServeRecorder.finish`).
            answer = {CONTROL_KEY: "episode_end", "episode_id": episode.episode_id if episode else None,
                      "steps": steps, "success": success if steps else None}  # fmt: skip
            self._close("episode_end", success)
        else:
            answer = {CONTROL_KEY: "error", "error": f"unknown control frame {verb!r} (episode_start, episode_end)"}
        await self.client.send(pack(answer))
        return None

    async def _fail(self, message: str, code: int, *, closed_by: str = "protocol_error") -> tuple[str, bool | None]:
        """Refuse: `message` to the client as a text frame and close reason, one line on stderr, close `code`."""
        where = f"episode {self.episode.episode_id}" if self.episode is not None else f"connection {self.number}"
        _log(where, f"{message} (closed {code})")
        await _refuse(self.client, message, code)
        return closed_by, (False if closed_by == "upstream_error" else None)


async def _refuse_raw(connection: ServerConnection, text: str, code: int, reason: str) -> None:
    """Relay an upstream's error text frame and its close code and reason unchanged."""
    try:
        await connection.send(text)
        await connection.close(code, _reason(reason))
    except ConnectionClosed:
        pass
