"""Replay buffers: uniform (for DDPG), proportional prioritized (for PE-DDPG, and
LAP with ``min_priority``) and rank-based prioritized.

All are the C++ engine of :mod:`pe_ddpg._core` with the same methods; this
module adds saving, loading and pickling, which need no speed.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, TypeVar

import numpy as np

from . import _core
from ._files import atomic_write
from ._text import one_line
from .config import Config, ConfigError

__all__ = [
    "Batch",
    "BufferFileError",
    "PrioritizedReplayBuffer",
    "RankPrioritizedReplayBuffer",
    "ReplayBuffer",
    "load_buffer",
    "make_buffer",
]

Batch = _core.Batch

MAGIC = b"PEDDPGRB"
FORMAT_VERSION = 1
_PREAMBLE = struct.Struct("<8sII")  # magic, format version, header length
_CHECKSUM = struct.Struct("<I")  # CRC-32 of every byte before it
_ARRAYS = ("rows", "generations", "steps", "priorities", "ranks")
# Every array starts at a multiple of this, so that loading can use the bytes in place.
_ALIGNMENT = 64
_SCALARS = ("size", "cursor", "max_priority", "rng_state")
# The dtypes the engine's arrays have (float32 rows, float64 priorities, int64 counts), in either byte order.
_DTYPES = frozenset(f"{order}{kind}" for order in "<>" for kind in ("f4", "f8", "i8"))

_Buffer = TypeVar("_Buffer", bound="_Persistence")


class BufferFileError(ValueError):
    """A buffer file that is truncated, corrupt, or holds another kind of buffer."""


class _Persistence:
    """Saving, loading and pickling, shared by every buffer through the engine's state."""

    _KIND: str

    def _arguments(self) -> dict[str, Any]:
        """The constructor's arguments, but the seed (the RNG state is restored instead)."""
        raise NotImplementedError

    if TYPE_CHECKING:  # provided by the engine classes this is mixed into

        def _export_state(self) -> dict[str, Any]: ...
        def _restore_state(self, state: dict[str, Any]) -> None: ...
        def __len__(self) -> int: ...

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the whole buffer to ``path``, atomically.

        The file holds everything needed to continue identically: transitions,
        cursor, size, priorities, max priority, generations and the RNG state.
        Its format is documented in docs/design/buffer-format.md; it is not pickle, so
        loading it never runs code.
        """
        state = self._export_state()
        arrays = [(name, _little_endian(state.pop(name))) for name in _ARRAYS if name in state]
        header = {
            "kind": self._KIND,
            "arguments": self._arguments(),
            "state": state,
            "arrays": [{"name": name, "dtype": a.dtype.str, "shape": list(a.shape)} for name, a in arrays],
        }
        encoded = json.dumps(header).encode()
        encoded += b" " * _padding(_PREAMBLE.size + len(encoded))
        chunks: list[bytes | memoryview] = [_PREAMBLE.pack(MAGIC, FORMAT_VERSION, len(encoded)), encoded]
        for _, array in arrays:
            # Flat first: memoryview refuses to cast a shape with a zero in it,
            # such as the (0, width) rows of an empty buffer.
            chunks += [memoryview(array.reshape(-1)).cast("B"), bytes(_padding(array.nbytes))]  # type: ignore[arg-type]

        def write(handle: BinaryIO) -> None:
            checksum = 0
            for chunk in chunks:
                handle.write(chunk)
                checksum = zlib.crc32(chunk, checksum)
            handle.write(_CHECKSUM.pack(checksum))

        atomic_write(path, write)

    @classmethod
    def load(cls: type[_Buffer], path: str | os.PathLike[str]) -> _Buffer:
        """Read a buffer written by :meth:`save`.

        Raises BufferFileError when the file is truncated or corrupt (its
        checksum does not match), holds another kind of buffer, or describes a
        state the engine could not have reached.
        """
        buffer: _Buffer = _load(path, cls)
        return buffer

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self), self._arguments(), self._export_state()))

    def __repr__(self) -> str:
        arguments = ", ".join(f"{key}={value!r}" for key, value in self._arguments().items())
        return f"{type(self).__name__}({arguments}, len={len(self)})"


class PrioritizedReplayBuffer(_Persistence, _core.PrioritizedReplayBuffer):
    """Proportional prioritized replay (Schaul et al., 2016) with importance weights.

    ``PrioritizedReplayBuffer(capacity, obs_shape, act_shape, *, alpha=0.6, eps=1e-6, min_priority=0.0, seed=None)``

    Transition i is sampled with probability ``P(i) = p_i / sum_k p_k`` where
    ``p_i = (|delta_i| + eps) ** alpha``; a new transition gets the priority of
    the largest ``|delta|`` seen so far (at least 1). A batch of B is stratified:
    ``[0, total)`` is cut into B equal ranges and one transition drawn from each.
    Its importance weights are ``w_i = (N P(i)) ** -beta / max_j (N P(j)) ** -beta`` with the
    maximum over the whole buffer, so every weight is at most 1 and beta = 0
    gives exactly 1.

    ``min_priority > 0`` stores ``p_i = max(|delta_i| + eps, min_priority) ** alpha``
    instead: LAP's priority rule (Fujimoto et al., 2020, "An Equivalence between
    Loss Functions and Non-Uniform Sampling in Experience Replay"), which is
    ``max(|delta|, 1) ** alpha`` with their ``alpha=0.4, min_priority=1.0`` and
    ``eps=0.0``. LAP uses no importance weights: sample with ``beta=0``, which
    gives weights of exactly 1. The default ``min_priority=0.0`` is the plain rule.

    Arrays come back as fresh float32 numpy arrays (``terminated`` as 0.0/1.0
    float32, ``steps``, the rewards each transition sums, as whole-number
    float32, ``indices`` and ``generations`` as int64); ``add(..., steps=k)``
    stores a k-step return (default 1). Pass ``batch.generations``
    back to :meth:`update_priorities` so that slots overwritten since the batch
    was sampled keep their new priority. All methods are thread-safe; the heavy
    ones release the GIL.
    """

    _KIND = "PrioritizedReplayBuffer"

    def _arguments(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "obs_shape": self.obs_shape, "act_shape": self.act_shape,
                "alpha": self.alpha, "eps": self.eps, "min_priority": self.min_priority}


class RankPrioritizedReplayBuffer(_Persistence, _core.RankPrioritizedReplayBuffer):
    """Rank-based prioritized replay (Schaul et al., 2016) with importance weights.

    ``RankPrioritizedReplayBuffer(capacity, obs_shape, act_shape, *, alpha=0.7, seed=None)``

    The filled slots are ranked by ``|delta|``, rank 1 the largest; of equal
    ``|delta|`` the one set last ranks first. Transition i is sampled with
    probability ``P(i) = rank(i) ** -alpha / sum_{r=1..N} r ** -alpha``. A new
    transition gets the largest ``|delta|`` seen so far (at least 1) and so
    rank 1. A batch of B is stratified over the ranks: the rank distribution is
    cut into B segments of equal probability and one transition drawn from each.
    Its importance weights are ``w_i = (N P(i)) ** -beta / max_j (N P(j)) ** -beta``, the
    maximum over the whole buffer, which is ``(rank(i) / N) ** (alpha * beta)``:
    at most 1, and exactly 1 for beta = 0. Schaul et al. use ``alpha=0.7`` and
    ``beta`` annealed from 0.5 to 1 for this variant.

    The order is exact (a counted B+ tree in the engine: O(log N) per new
    priority and per draw; see docs/design/engine.md). :meth:`priorities` returns the
    stored ``|delta|`` and :meth:`ranks` the ranks. The rest is as in
    :class:`PrioritizedReplayBuffer`: generations, thread safety, the GIL
    released by the heavy methods, save/load and pickling.
    """

    _KIND = "RankPrioritizedReplayBuffer"

    def _arguments(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "obs_shape": self.obs_shape, "act_shape": self.act_shape,
                "alpha": self.alpha}


class ReplayBuffer(_Persistence, _core.ReplayBuffer):
    """Uniform replay, as in DDPG, with the same methods as PrioritizedReplayBuffer.

    ``ReplayBuffer(capacity, obs_shape, act_shape, *, seed=None)``

    Batches are drawn uniformly with replacement, their weights are all 1.0, and
    :meth:`update_priorities` checks its arguments like the prioritized buffer
    does and then ignores them: DDPG and PE-DDPG run the same training loop.
    """

    _KIND = "ReplayBuffer"

    def _arguments(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "obs_shape": self.obs_shape, "act_shape": self.act_shape}


AnyBuffer = PrioritizedReplayBuffer | RankPrioritizedReplayBuffer | ReplayBuffer


def load_buffer(path: str | os.PathLike[str]) -> AnyBuffer:
    """Read a buffer file written by any buffer's save(), whichever kind it holds.

    Raises BufferFileError, naming the file, when it is truncated or corrupt, or when its header describes what no
    save() writes (a capacity beyond the memory it is loaded on, nesting too deep to parse, an unknown dtype or shape).
    """
    buffer: AnyBuffer = _load(path, None)
    return buffer


def _load(path: str | os.PathLike[str], expected: type[Any] | None) -> Any:
    data = Path(path).read_bytes()
    try:
        header, arrays = _parse(data)
        kinds = {cls._KIND: cls for cls in (PrioritizedReplayBuffer, RankPrioritizedReplayBuffer, ReplayBuffer)}
        kind = header["kind"]
        if not isinstance(kind, str) or kind not in kinds:
            raise BufferFileError(f"unknown buffer kind {kind!r}")
        if expected is not None and kind != expected._KIND:
            raise BufferFileError(f"holds a {kind}, not a {expected._KIND}")
        if not isinstance(header["arguments"], dict):
            raise BufferFileError("the header's arguments are not a mapping")
        return _rebuild(expected or kinds[kind], header["arguments"], {**header["state"], **arrays})
    except BufferFileError as error:
        raise BufferFileError(f"{path}: {one_line(error)}") from None
    except MemoryError as error:
        # The engine checks the memory a capacity needs before it allocates any, so this is its refusal.
        raise BufferFileError(f"{path}: describes a buffer too large for memory ({one_line(error)})") from None
    except RecursionError:
        raise BufferFileError(f"{path}: not a valid buffer file (its header is nested too deeply)") from None
    except (ValueError, TypeError, KeyError, IndexError, OverflowError, RuntimeError) as error:
        # RuntimeError: pybind11's cast_error, for a header value of a type the engine cannot take.
        raise BufferFileError(f"{path}: not a valid buffer file ({type(error).__name__}: {one_line(error)})") from None


def _rebuild(cls: type[Any], arguments: dict[str, Any], state: dict[str, Any]) -> Any:
    arguments = {**arguments, "obs_shape": tuple(arguments["obs_shape"]),
                 "act_shape": tuple(arguments["act_shape"])}
    buffer = cls(**arguments, seed=0)
    if "steps" not in state:  # saved or pickled before n-step returns: every transition one step
        state = {**state, "steps": np.ones(int(state["size"]), dtype=np.int64)}
    buffer._restore_state({**state, "rng_state": tuple(state["rng_state"])})
    return buffer


def _padding(length: int) -> int:
    """Bytes that bring ``length`` to the next multiple of the array alignment."""
    return -length % _ALIGNMENT


def _little_endian(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))


def _parse(data: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Split a buffer file into its header and its arrays, checking every length and the checksum."""
    if len(data) < _PREAMBLE.size + _CHECKSUM.size:
        raise BufferFileError(f"truncated: {len(data)} bytes is shorter than any buffer file")
    magic, version, header_length = _PREAMBLE.unpack_from(data)
    if magic != MAGIC:
        raise BufferFileError("not a pe_ddpg buffer file (wrong magic bytes)")
    if version != FORMAT_VERSION:
        raise BufferFileError(f"format version {version}; this pe_ddpg reads version {FORMAT_VERSION}")
    body_end = len(data) - _CHECKSUM.size
    (stored_checksum,) = _CHECKSUM.unpack_from(data, body_end)
    if zlib.crc32(memoryview(data)[:body_end]) != stored_checksum:
        raise BufferFileError("corrupt or truncated: the checksum does not match the content")
    offset = _PREAMBLE.size + header_length
    if offset > body_end:
        raise BufferFileError("truncated inside the header")
    header = json.loads(data[_PREAMBLE.size:offset])
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), list):
        raise BufferFileError("the header is not a mapping with a list of arrays")
    arrays: dict[str, np.ndarray] = {}
    for spec in header["arrays"]:
        name, dtype, shape = _array_spec(spec)
        nbytes = dtype.itemsize * math.prod(shape)
        if offset % _ALIGNMENT or offset + nbytes > body_end:
            raise BufferFileError(f"truncated inside the array {name!r}")
        raw = np.frombuffer(data, dtype=dtype, count=nbytes // dtype.itemsize, offset=offset).reshape(shape)
        arrays[name] = raw if dtype.isnative else raw.astype(dtype.newbyteorder("="))
        offset += nbytes + _padding(nbytes)
    if offset != body_end:
        raise BufferFileError(f"{body_end - offset} unexpected bytes after the arrays")
    if not isinstance(header.get("state"), dict) or set(header["state"]) != set(_SCALARS):
        state = header.get("state")
        raise BufferFileError(f"header state has fields {sorted(state) if isinstance(state, dict) else state!r}, "
                              f"expected {sorted(_SCALARS)}")
    state = header["state"]
    rng_state = state["rng_state"]
    if (type(state["size"]) is not int or type(state["cursor"]) is not int
            or type(state["max_priority"]) not in (int, float) or not isinstance(rng_state, list)
            or len(rng_state) != 4 or not all(type(word) is int for word in rng_state)):
        raise BufferFileError("header state must hold whole numbers size and cursor, a number max_priority and "
                              "four whole numbers rng_state")
    return header, arrays


def _array_spec(spec: object) -> tuple[str, np.dtype[Any], tuple[int, ...]]:
    """An array's name, dtype and shape from its header entry, each checked: the shape is what the file's bytes are
    measured against, so it must be whole numbers (in Python's integers, which cannot overflow)."""
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise BufferFileError(f"an array's entry is not a mapping with a name: {spec!r}")
    name = spec["name"]
    if name not in _ARRAYS:
        raise BufferFileError(f"unknown array {name!r}")
    if not isinstance(spec.get("dtype"), str) or spec["dtype"] not in _DTYPES:
        raise BufferFileError(f"the array {name!r} has the dtype {spec.get('dtype')!r}, not one the engine stores")
    shape = spec.get("shape")
    if not isinstance(shape, list) or not all(type(n) is int and n >= 0 for n in shape):
        raise BufferFileError(f"the array {name!r} has the shape {shape!r}, not a list of whole numbers")
    return name, np.dtype(spec["dtype"]), tuple(shape)


def make_buffer(config: Config, obs_dim: int, act_dim: int, seed: int, capacity: int | None = None) -> AnyBuffer:
    """The replay buffer that makes the algorithm: uniform for DDPG, TD3 and PAL, else as ``prioritization`` says.

    capacity: the slots (default buffer_size; a replay shard holds its part of it).
    Raises ConfigError when the buffer cannot fit in the memory available.
    """
    capacity = config.buffer_size if capacity is None else capacity
    try:
        if not config.prioritized:
            return ReplayBuffer(capacity, obs_dim, act_dim, seed=seed)
        if config.prioritization == "rank":
            return RankPrioritizedReplayBuffer(capacity, obs_dim, act_dim, alpha=config.alpha, seed=seed)
        # LAP: the proportional buffer with every priority at least 1 (Fujimoto et al., 2020).
        min_priority = 1.0 if config.prioritization == "lap" else 0.0
        return PrioritizedReplayBuffer(capacity, obs_dim, act_dim, alpha=config.alpha,
                                       eps=config.priority_eps, min_priority=min_priority, seed=seed)
    except MemoryError as error:
        raise ConfigError(f"buffer_size={config.buffer_size:_}: {error}") from None
