"""openpi's wire format: msgpack frames whose numpy arrays are maps of bytes (written here, not imported).

openpi (`packages/openpi-client/src/openpi_client/msgpack_numpy.py`) packs a numpy array as the map
`{b"__ndarray__": True, b"data": <bytes>, b"dtype": <dtype.str>, b"shape": <list>}` and a numpy
scalar as `{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}`, with msgpack's
default `use_bin_type=True`; arrays of object, void or complex dtype are refused. `packb` and
`unpackb` are that codec. openpi-client itself pins `numpy<2`, so town does not depend on it.

`MapFrame` reads a frame's top-level map without rebuilding it: the proxy replaces the prompt's
bytes and adds the metadata's `town` key while every other byte stays as the peer sent it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from schema.errors import DataError

_ND, _GENERIC = b"__ndarray__", b"__npgeneric__"
_UNSUPPORTED_KINDS = ("V", "O", "c")
# The msgpack errors a malformed frame raises (ExtraData, FormatError, StackError are ValueErrors).
_MSGPACK_ERRORS = (ValueError, TypeError, KeyError, OverflowError, msgpack.exceptions.UnpackException)


class WireError(DataError):
    """A frame that is not openpi's wire format (bad msgpack, a malformed array, not a map)."""


def _pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _UNSUPPORTED_KINDS:
        raise ValueError(f"unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {_ND: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {_GENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj: dict[Any, Any]) -> Any:
    if _ND in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if _GENERIC in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """`obj` as one openpi frame (numpy arrays and scalars as openpi packs them)."""
    return bytes(msgpack.packb(obj, default=_pack_array))


def unpackb(data: bytes) -> Any:
    """One openpi frame decoded, arrays as read-only numpy views of the frame; `WireError` if it is not one."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_array)
    except _MSGPACK_ERRORS as err:
        raise WireError(f"not an openpi msgpack frame: {type(err).__name__}: {err}") from None


@dataclass(frozen=True)
class MapFrame:
    """A frame holding one msgpack map, with the byte span of each entry (keys decoded, values not)."""

    data: bytes
    # Bytes of the map's header (its entry count).
    header: bytes
    # key -> (start of its key, start of its value, end of its value), in frame order.
    spans: dict[Any, tuple[int, int, int]]

    @classmethod
    def parse(cls, data: bytes) -> MapFrame:
        """Split `data`; `WireError` when it is not exactly one map with distinct, hashable keys."""
        unpacker = msgpack.Unpacker(max_buffer_size=max(len(data), 1), strict_map_key=False)
        unpacker.feed(data)
        try:
            count = unpacker.read_map_header()
            header = data[: unpacker.tell()]
            spans: dict[Any, tuple[int, int, int]] = {}
            for _ in range(count):
                key_start = unpacker.tell()
                key = unpacker.unpack()
                value_start = unpacker.tell()
                unpacker.skip()
                if key in spans:
                    raise WireError(f"the frame's map holds the key {key!r} twice")
                spans[key] = (key_start, value_start, unpacker.tell())
        except msgpack.exceptions.OutOfData:
            raise WireError("the frame ends inside its map") from None
        except WireError:
            raise
        except _MSGPACK_ERRORS as err:
            raise WireError(f"not a msgpack map: {type(err).__name__}: {err}") from None
        if unpacker.tell() != len(data):
            raise WireError(f"{len(data) - unpacker.tell()} bytes after the frame's map")
        return cls(data, header, spans)

    def value(self, key: Any) -> Any:
        """The decoded value under `key` (KeyError when absent)."""
        _, start, end = self.spans[key]
        return unpackb(self.data[start:end])

    def decoded(self) -> dict[Any, Any]:
        """The whole map decoded (arrays as numpy views)."""
        return {key: unpackb(self.data[start:end]) for key, (_, start, end) in self.spans.items()}

    def replaced(self, key: Any, value: Any) -> bytes:
        """The frame with the value under `key` replaced by `value` packed; every other byte as it was."""
        _, start, end = self.spans[key]
        return self.data[:start] + packb(value) + self.data[end:]

    def extended(self, entries: Mapping[Any, Any]) -> bytes:
        """The frame with `entries` added at the end of its map (replacing keys it already holds)."""
        kept = [self.data[k:e] for key, (k, _, e) in self.spans.items() if key not in entries]
        added = [packb(key) + packb(value) for key, value in entries.items()]
        count = len(kept) + len(added)
        header = bytes(msgpack.Packer().pack_map_header(count))
        return header + b"".join(kept) + b"".join(added)


# Integers beyond this magnitude have no exact float64 (the trace's action values).
_EXACT_INT = 2**53


def action_chunk(actions: Any) -> tuple[tuple[float, ...], tuple[int, ...] | None]:
    """(values in row-major order, shape) of a reply's `actions`, as a step records it; shape None for a 1-D one.

    Only a real numeric array is an action: a numpy array (or a msgpack array of arrays) of floats of
    at most 64 bits or of integers a float64 holds exactly, with at least one dimension and every
    dimension at least 1. Anything else (booleans, complex numbers, strings, a 0-d array or scalar, an
    empty or ragged list, a (10, 0) chunk) is a `WireError` naming what it is: the trace records the
    action the client receives exactly, or the client does not receive it."""
    if isinstance(actions, np.ndarray):
        array = actions
    elif isinstance(actions, list | tuple):
        array = _list_array(actions)
    else:
        raise WireError(f"'actions' is a {type(actions).__name__}, not an array of numbers")
    kind = array.dtype.kind
    if kind not in "fiu" or (kind == "f" and array.dtype.itemsize > 8):
        raise WireError(f"'actions' has dtype {array.dtype}: an action is real numbers (float or integer)")
    if array.ndim == 0 or 0 in array.shape:
        raise WireError(f"'actions' has shape {list(array.shape)}: an action has every dimension at least 1")
    if kind in "iu" and array.dtype.itemsize > 4 and not -_EXACT_INT <= array.min() <= array.max() <= _EXACT_INT:
        raise WireError("'actions' holds integers beyond 2**53, which no float64 holds exactly")
    values = tuple(array.astype(np.float64).ravel().tolist())
    return values, (tuple(int(n) for n in array.shape) if array.ndim > 1 else None)


def _list_array(actions: list[Any] | tuple[Any, ...]) -> np.ndarray:
    """A msgpack array of numbers (nested, rectangular) as a numpy array; `WireError` for anything else."""
    try:
        array = np.array(actions, dtype=object)
    except ValueError as err:  # more dimensions than numpy has, or an inconsistent nesting
        raise WireError(f"'actions' is not a rectangular array of numbers: {err}") from None
    leaves = array.ravel().tolist()
    odd = [v for v in leaves if isinstance(v, bool) or not isinstance(v, int | float)][:1]
    if odd and isinstance(odd[0], list | tuple):
        raise WireError("'actions' is not a rectangular array of numbers (its rows differ in length)")
    if odd:
        raise WireError(f"'actions' holds a {type(odd[0]).__name__} ({odd[0]!r:.40}): an action is real numbers")
    if not all(-_EXACT_INT <= v <= _EXACT_INT for v in leaves if isinstance(v, int)):
        raise WireError("'actions' holds integers beyond 2**53, which no float64 holds exactly")
    return array.astype(np.float64)
