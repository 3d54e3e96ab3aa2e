"""Hostile containers cost bounded time and memory: exit 2 with one line, never a hang or an allocation
sized by a field of the file (`schema.container.Limits`, `town verify --max-*-bytes`)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
import zstandard

from schema.container import MCAP_MAGIC, Limits
from town_cli.main import main
from verifier.scan import check_file


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def _one_chunk_file(path: Path, declared: int, compressed: bytes) -> Path:
    """Magic, a town Header, one zstd chunk claiming `declared` bytes, DataEnd, Footer, magic."""
    chunk = struct.pack("<QQQI", 0, 0, declared, 0) + _string("zstd") + struct.pack("<Q", len(compressed)) + compressed
    header = _record(0x01, _string("town") + _string("bomb"))
    closing = _record(0x0F, struct.pack("<I", 0)) + _record(0x02, struct.pack("<QQI", 0, 0, 0))
    body = header + _record(0x06, chunk) + closing
    path.write_bytes(MCAP_MAGIC + body + MCAP_MAGIC)
    return path


def _zeros_without_size(mib: int) -> bytes:
    """A zstd frame of `mib` MiB of zeros that does not state its size (so only the output bound stops it)."""
    stream = zstandard.ZstdCompressor().compressobj()
    parts = [stream.compress(b"\0" * (1 << 20)) for _ in range(mib)]
    return b"".join([*parts, stream.flush()])


BOMBS = [
    ("declares-1-GiB", lambda p: _one_chunk_file(p, 1 << 30, zstandard.ZstdCompressor().compress(b"\0" * 1024)),
     "past the limit"),
    ("inflates-past-its-declared-size", lambda p: _one_chunk_file(p, 1024, _zeros_without_size(64)),
     "corrupted chunk"),
    ("frame-states-another-size", lambda p: _one_chunk_file(p, 1024, zstandard.ZstdCompressor().compress(b"\0" * 4096)),
     "its zstd frame holds 4096 bytes"),
]  # fmt: skip


@pytest.mark.parametrize(("build", "text"), [b[1:] for b in BOMBS], ids=[b[0] for b in BOMBS])
def test_a_decompression_bomb_is_refused_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       build, text: str) -> None:  # type: ignore[no-untyped-def]  # fmt: skip
    path = build(tmp_path / "bomb.mcap")
    assert path.stat().st_size < 100_000
    report = check_file(path)
    assert report.exit_code == 2 and report.error is not None and text in report.error
    assert main(["verify", str(path)]) == 2


def test_the_limits_are_options(tmp_path: Path) -> None:
    path = _one_chunk_file(tmp_path / "small.mcap", 4096, zstandard.ZstdCompressor().compress(b"\0" * 4096))
    tight = check_file(path, limits=Limits(max_chunk_bytes=1024))
    assert tight.error is not None and "past the limit of 1024" in tight.error
    assert main(["verify", str(path), "--max-chunk-bytes", "0"]) == 3
