"""`town serve`: the TOWN gate as a websocket proxy in front of an openpi policy server.

    town serve --upstream ws://gpu-box:8000 --port 8001 --out traces/serve/

Any unmodified openpi client (`openpi_client.WebsocketClientPolicy`) connects to the proxy as if it
were the policy server (openpi's protocol: `town_cli.openpi_wire`). Per connection the proxy opens
its own upstream connection (forwarding the client's `Authorization` header) and passes the
upstream's metadata on with a `"town"` key added. Per episode the gate resolves the client's
`"prompt"` once, before the first action (in a worker thread: the event loop keeps serving); every
request of the episode goes upstream with the resolved prompt in place of the instruction and every
other byte as the client sent it; the upstream's reply goes back byte for byte, after its step is
in the trace (`town_cli.serve_trace`).

Episodes: `{"__town__": "episode_start", "episode_id": ID, "prompt"?: ...}` and
`{"__town__": "episode_end", "success"?: bool}` frames, answered by the proxy and never forwarded;
without them a new episode starts whenever the client's prompt changes. Within an episode opened
by `episode_start` the prompt is locked: another one is refused. An upstream error (openpi sends
the traceback as a text frame, then closes with 1011) is relayed the same way and fails the
episode; a client that disconnects ends its episode. Errors of the client's own (a frame that is
not openpi's format, a missing prompt, a reused episode id, an episode id over 256 characters or a
prompt over `MAX_INSTRUCTION_CHARS`) are a text frame and close code 1008. A reply whose `"actions"`
is not a real numeric array with every dimension at least 1 (`openpi_wire.action_chunk`) is not
relayed: a text frame, close code 1011, nothing recorded for it. An episode in which no step ran
is recorded unjudged (`success` None) whatever its end said.

The upstream's metadata frame is pinned at start (its SHA-256; for an upstream that wants a client's
key, the first connection's), with or without `--policy-sha256`: a connection whose upstream sends
other metadata serves another policy, and is refused with 1011 before its first frame.

Exit codes: 0 stopped by SIGINT or SIGTERM with the trace closed, 2 bad data, 3 bad usage (an
option, `--out`, a port in use), 4 the upstream cannot be reached at start.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from schema.cli_support import EXIT_OK
from schema.errors import UsageError
from town_cli.keys import add_sign_option
from town_core.options import add_profile_arguments, add_routing_arguments, add_threads_argument, config_from_args

if TYPE_CHECKING:
    from schema.records import PolicyInfo

# The upstream policy server cannot be reached (or does not speak openpi's protocol) at start.
EXIT_UPSTREAM = 4
BACKEND = "openpi"
_SHA256 = re.compile(r"[0-9a-f]{64}")
_URL = re.compile(r"^wss?://[^\s/]+(/\S*)?$")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town serve`."""
    p.add_argument("--upstream", required=True, metavar="URL", help="the openpi policy server, ws://HOST:PORT")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: 127.0.0.1)")
    p.add_argument("--port", type=int, default=8001, help="port to listen on; 0 picks a free one (default: 8001)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder for the run's trace, serve-<run id>.mcap (created if absent)")  # fmt: skip
    p.add_argument("--policy-id", default=None, help="id of the upstream's frozen policy (default: from --upstream)")
    p.add_argument("--policy-sha256", default=None, metavar="HEX",
                   help="its parameter SHA-256 (default: the SHA-256 of the upstream's metadata frame)")  # fmt: skip
    p.add_argument("--upstream-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the upstream's handshake (default: 10)")  # fmt: skip
    add_profile_arguments(p, renderer="pi05")
    add_routing_arguments(p)
    add_threads_argument(p)
    add_sign_option(p)


def _port_ok(url: str) -> bool:
    """Whether the URL's host is named and its port, if given, is one a connection can use (1 to 65535)."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    try:
        port = parts.port  # ValueError for a port that is not a number from 0 to 65535
    except ValueError:
        return False
    return bool(parts.hostname) and port != 0


def _policy_option(policy_id: str | None, sha256: str | None) -> PolicyInfo | None:
    from schema.records import PolicyInfo

    if policy_id is None and sha256 is None:
        return None
    if policy_id is None or sha256 is None:
        raise UsageError("pass --policy-id and --policy-sha256 together")
    if not policy_id:
        raise UsageError("--policy-id must not be empty")
    if not _SHA256.fullmatch(sha256):
        raise UsageError(f"--policy-sha256 must be 64 lowercase hex digits, got {sha256!r}")
    return PolicyInfo(policy_id=policy_id, parameter_sha256=sha256)


def _out_folder(out: str) -> Path:
    """`--out`, checked: an existing folder, or a name in an existing folder (created by `_create`).

    Nothing in it is ever replaced (the trace's name is the run's fresh id, created exclusively), so an
    input beside it is safe."""
    from schema.outputs import OutputError

    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise OutputError(folder, "is not a folder (--out names the folder the trace goes into)")
    if not folder.exists() and not folder.parent.is_dir():
        raise OutputError(folder, f"no such folder {folder.parent} to create it in")
    return folder


def _create(folder: Path) -> None:
    from schema.outputs import OutputError

    try:
        folder.mkdir(exist_ok=True)
    except OSError as err:
        raise OutputError(folder, f"cannot create: {err.strerror or err}") from err


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM; then close the trace (and verify and sign it with --sign)."""
    import asyncio

    from schema.hashing import sha256_bytes
    from schema.records import PolicyInfo
    from town_cli.serve_proxy import Proxy, UpstreamAuthError, UpstreamError, probe_upstream
    from town_cli.serve_trace import ServeRecorder
    from town_core.interface import TownInterface

    if not _URL.match(args.upstream) or not _port_ok(args.upstream):
        raise UsageError(f"--upstream {args.upstream!r}: expected ws://HOST:PORT or wss://HOST:PORT"
                         " (a port from 1 to 65535)")  # fmt: skip
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be between 0 and 65535, got {args.port}")
    if not args.upstream_timeout > 0:
        raise UsageError(f"--upstream-timeout must be a positive number of seconds, got {args.upstream_timeout}")
    config = config_from_args(args)
    policy = _policy_option(args.policy_id, args.policy_sha256)
    folder = _out_folder(args.out)
    key = None
    if args.sign is not None:
        from schema.signing import load_signing_key

        key = load_signing_key(args.sign)
    metadata: bytes | None = None
    try:
        metadata = asyncio.run(probe_upstream(args.upstream, timeout=args.upstream_timeout))
    except UpstreamAuthError as err:
        if policy is None:
            raise UsageError(f"--upstream: {err}: the proxy cannot read its metadata without a client's key, so "
                             "name the policy with --policy-id and --policy-sha256") from None  # fmt: skip
    except UpstreamError as err:
        print(f"town serve: upstream error: {err}", file=sys.stderr)
        return EXIT_UPSTREAM
    # The upstream's metadata is pinned (with or without --policy-sha256): a server whose metadata changes serves
    # another policy, and its connections are refused. One that wants a client's key: the first connection pins it.
    pinned = sha256_bytes(metadata) if metadata is not None else None
    if policy is None:
        assert pinned is not None
        # Without --policy-id: the upstream's own metadata names it.
        policy = PolicyInfo(policy_id=f"openpi:{args.upstream}", parameter_sha256=pinned)
    _create(folder)
    town = TownInterface(config, threads=args.threads)
    trace = folder / f"serve-{town.run_id}.mcap"
    if key is not None:
        from town_cli.keys import check_signature_outputs

        check_signature_outputs([trace], key, force=False)
    proxy = Proxy(town, lambda: ServeRecorder(town, trace, policy, backend=BACKEND, upstream=args.upstream),
                  args.upstream, pinned_metadata=pinned, timeout=args.upstream_timeout)  # fmt: skip
    try:
        asyncio.run(proxy.serve(args.host, args.port))  # the trace is created once the port is bound
    except BaseException:
        if proxy.recorder is not None:
            proxy.recorder.abort()  # left as a killed proxy's: recoverable, never passing for complete
        raise
    assert proxy.recorder is not None
    proxy.recorder.close()
    print(f"town serve: {proxy.recorder.episodes} episodes, {proxy.requests} requests -> {trace}", flush=True)
    if key is not None:
        from town_cli.keys import print_signed, sign_traces

        print_signed(sign_traces([trace], key, force=False))
    return EXIT_OK
