"""Determinism under a seed, save/load and pickle round trips, and damaged files.

After save/load or pickle the buffer must continue exactly as the original
would: the next batches (every field), priorities, max priority, generations
and RNG state are identical. A truncated, corrupt or foreign file raises
BufferFileError (a ValueError), never garbage.
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import struct
import zlib

import numpy as np
import pytest
from pe_ddpg import BufferFileError, PrioritizedReplayBuffer, RankPrioritizedReplayBuffer, ReplayBuffer, load_buffer
from pe_ddpg.buffers import FORMAT_VERSION
from reference_model import assert_same_batch, assert_same_state, state_of, transitions

KINDS = [PrioritizedReplayBuffer, ReplayBuffer]


def make(kind, seed: int = 123, **kwargs):
    if kind is PrioritizedReplayBuffer:
        kwargs.setdefault("alpha", 0.7)
        kwargs.setdefault("eps", 1e-3)
    return kind(37, (3, 2), 2, seed=seed, **kwargs)


def history(buf, rng: np.random.Generator, steps: int = 30) -> list:
    """A mixed run of adds, extends, samples and updates (stale ones included); returns the batches."""
    batches = []
    for step in range(steps):
        n = int(rng.integers(0, 12))
        buf.extend(*transitions(n, buf.obs_shape, buf.act_shape, start=100 * step))
        buf.add(*(field[0] for field in transitions(1, buf.obs_shape, buf.act_shape, start=100 * step + 50)))
        batch = buf.sample(int(rng.integers(1, 40)), beta=float(rng.uniform()))
        batches.append(batch)
        deltas = rng.normal(size=len(batch)) * 10.0 ** rng.uniform(-3, 2)
        if step % 3:
            buf.update_priorities(batch.indices, deltas, generations=batch.generations)
        else:
            buf.update_priorities(batch.indices, deltas)
    return batches


def continue_identically(a, b, rng_seed: int = 5, steps: int = 10) -> None:
    """a and b must behave the same from here on: the same batches for the same calls."""
    assert_same_state(state_of(a), state_of(b))
    ra, rb = np.random.default_rng(rng_seed), np.random.default_rng(rng_seed)
    for x, y in zip(history(a, ra, steps), history(b, rb, steps), strict=True):
        assert_same_batch(x, y)
    assert_same_state(state_of(a), state_of(b))


# ---------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_same_batches(kind):
    a, b = make(kind, seed=2024), make(kind, seed=2024)
    for x, y in zip(history(a, np.random.default_rng(0)), history(b, np.random.default_rng(0)), strict=True):
        assert_same_batch(x, y)
    assert_same_state(state_of(a), state_of(b))


@pytest.mark.parametrize("kind", KINDS)
def test_different_seeds_differ(kind):
    a, b = make(kind, seed=1), make(kind, seed=2)
    for buf in (a, b):
        buf.extend(*transitions(37, buf.obs_shape, buf.act_shape))
    assert not np.array_equal(a.sample(64).indices, b.sample(64).indices)


@pytest.mark.parametrize("kind", KINDS)
def test_no_seed_is_random(kind):
    a, b = make(kind, seed=None), make(kind, seed=None)
    for buf in (a, b):
        buf.extend(*transitions(37, buf.obs_shape, buf.act_shape))
    assert not np.array_equal(a.sample(64).indices, b.sample(64).indices)


@pytest.mark.parametrize("kind", KINDS)
def test_numpy_integer_seed(kind):
    a, b = make(kind, seed=np.uint64(2**64 - 1)), make(kind, seed=2**64 - 1)
    for buf in (a, b):
        buf.extend(*transitions(37, buf.obs_shape, buf.act_shape))
    assert_same_batch(a.sample(20), b.sample(20))


# ---------------------------------------------------------------- save / load / pickle


@pytest.mark.parametrize("kind", KINDS)
def test_save_load_continues_identically(kind, tmp_path):
    buf = make(kind)
    history(buf, np.random.default_rng(1))
    path = tmp_path / "buffer.pedb"
    buf.save(path)
    loaded = kind.load(path)
    assert type(loaded) is kind
    assert (loaded.capacity, loaded.obs_shape, loaded.act_shape, len(loaded)) == (37, (3, 2), (2,), len(buf))
    if kind is PrioritizedReplayBuffer:
        assert (loaded.alpha, loaded.eps, loaded.max_priority) == (buf.alpha, buf.eps, buf.max_priority)
        np.testing.assert_array_equal(loaded.priorities(), buf.priorities())
        assert loaded.total_priority == buf.total_priority
    assert_same_batch(loaded.sample(50, beta=0.4), buf.sample(50, beta=0.4))
    continue_identically(buf, loaded)


@pytest.mark.parametrize("kind", KINDS)
def test_save_load_accepts_str_paths_and_partial_buffers(kind, tmp_path):
    buf = make(kind)
    buf.extend(*transitions(5, buf.obs_shape, buf.act_shape))
    path = os.path.join(tmp_path, "partial.bin")
    buf.save(path)
    loaded = kind.load(path)
    assert len(loaded) == 5
    continue_identically(buf, loaded)


@pytest.mark.parametrize("kind", KINDS)
def test_empty_buffer_round_trips(kind, tmp_path):
    buf = make(kind)
    buf.save(tmp_path / "empty")
    loaded = kind.load(tmp_path / "empty")
    assert len(loaded) == 0
    continue_identically(buf, loaded)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_pickle_continues_identically(kind, protocol):
    buf = make(kind)
    history(buf, np.random.default_rng(2))
    clone = pickle.loads(pickle.dumps(buf, protocol=protocol))
    assert type(clone) is kind
    assert_same_batch(clone.sample(33), buf.sample(33))
    continue_identically(buf, clone)


@pytest.mark.parametrize("kind", KINDS)
def test_copy_and_deepcopy_are_independent(kind):
    buf = make(kind)
    history(buf, np.random.default_rng(3))
    for duplicate in (copy.copy, copy.deepcopy):
        clone = duplicate(buf)
        assert clone is not buf
        continue_identically(buf, clone)
    clone = copy.deepcopy(buf)
    before = state_of(clone)
    history(buf, np.random.default_rng(4))  # changing the original leaves the copy alone
    assert_same_state(before, state_of(clone))


def test_loaded_buffer_keeps_stale_detection(tmp_path):
    """Generations survive a round trip: a batch sampled before saving is stale after an overwrite."""
    buf = PrioritizedReplayBuffer(4, 1, 1, alpha=1.0, eps=0.0, seed=0)
    buf.extend(*transitions(4, (1,), (1,)))
    batch = buf.sample(4)
    buf.save(tmp_path / "b")
    loaded = PrioritizedReplayBuffer.load(tmp_path / "b")
    loaded.add([5.0], [5.0], 5.0, [5.0], False)
    loaded.update_priorities(batch.indices, [9.0, 9.0, 9.0, 9.0], generations=batch.generations)
    np.testing.assert_array_equal(loaded.priorities(), [1.0, 9.0, 9.0, 9.0])
    assert loaded.max_priority == 9.0


def test_save_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "b"
    first = make(PrioritizedReplayBuffer)
    first.extend(*transitions(3, first.obs_shape, first.act_shape))
    first.save(path)
    second = make(PrioritizedReplayBuffer)
    second.extend(*transitions(30, second.obs_shape, second.act_shape))
    second.save(path)
    assert len(PrioritizedReplayBuffer.load(path)) == 30
    assert sorted(os.listdir(tmp_path)) == ["b"], "no temporary file is left behind"


def test_save_into_a_missing_directory_fails_cleanly(tmp_path):
    buf = make(ReplayBuffer)
    with pytest.raises(FileNotFoundError):
        buf.save(tmp_path / "missing" / "b")
    assert os.listdir(tmp_path) == []


def test_load_missing_file():
    with pytest.raises(FileNotFoundError):
        PrioritizedReplayBuffer.load("/nonexistent/dir/buffer")


# ---------------------------------------------------------------- damaged and foreign files


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Bytes of a saved prioritized buffer (wrapped, with updates), and of a uniform one."""
    directory = tmp_path_factory.mktemp("saved")
    out = {}
    for kind in KINDS:
        buf = make(kind)
        history(buf, np.random.default_rng(6))
        buf.save(directory / kind.__name__)
        out[kind] = (directory / kind.__name__).read_bytes()
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_files_are_rejected(kind, saved, tmp_path):
    data = saved[kind]
    path = tmp_path / "cut"
    cuts = sorted(
        {
            0,
            1,
            8,
            16,
            19,
            20,
            23,
            40,
            200,
            len(data) // 2,
            len(data) - 64,
            len(data) - 5,
            len(data) - 4,
            len(data) - 1,
        }
    )
    for cut in cuts:
        path.write_bytes(data[:cut])
        with pytest.raises(BufferFileError):
            kind.load(path)


@pytest.mark.parametrize("kind", KINDS)
def test_corrupted_bytes_are_rejected(kind, saved, tmp_path):
    data = saved[kind]
    path = tmp_path / "flipped"
    rng = np.random.default_rng(0)
    positions = sorted(
        {
            0,
            7,
            8,
            12,
            16,
            30,
            len(data) // 3,
            len(data) // 2,
            len(data) - 100,
            len(data) - 4,
            len(data) - 1,
            *rng.integers(0, len(data), 20).tolist(),
        }
    )
    for position in positions:
        damaged = bytearray(data)
        damaged[position] ^= 0x10
        path.write_bytes(bytes(damaged))
        with pytest.raises(BufferFileError):
            kind.load(path)


@pytest.mark.parametrize("kind", KINDS)
def test_trailing_bytes_are_rejected(kind, saved, tmp_path):
    path = tmp_path / "longer"
    path.write_bytes(saved[kind] + b"\0" * 8)
    with pytest.raises(BufferFileError):
        kind.load(path)


def test_foreign_files_are_rejected(tmp_path):
    path = tmp_path / "foreign"
    for content in (
        b"",
        b"hello world, not a buffer at all",
        pickle.dumps(make(ReplayBuffer)),
        os.urandom(4096),
    ):
        path.write_bytes(content)
        for kind in KINDS:
            with pytest.raises(BufferFileError):
                kind.load(path)


def test_loading_the_other_kind_is_rejected(saved, tmp_path):
    path = tmp_path / "other"
    path.write_bytes(saved[ReplayBuffer])
    with pytest.raises(BufferFileError, match="ReplayBuffer"):
        PrioritizedReplayBuffer.load(path)
    path.write_bytes(saved[PrioritizedReplayBuffer])
    with pytest.raises(BufferFileError, match="PrioritizedReplayBuffer"):
        ReplayBuffer.load(path)


def test_buffer_file_error_is_a_value_error(saved, tmp_path):
    path = tmp_path / "cut"
    path.write_bytes(saved[PrioritizedReplayBuffer][:100])
    with pytest.raises(ValueError, match=str(path)):
        PrioritizedReplayBuffer.load(path)


# A file with a valid checksum that describes a state no buffer can reach must be
# rejected too. The format (docs/design/buffer-format.md): preamble "<8sII" (magic,
# version, header length), a JSON header, arrays each padded to 64 bytes, CRC-32.

PREAMBLE = struct.Struct("<8sII")


def split(data: bytes) -> tuple[dict, bytes]:
    _, _, header_length = PREAMBLE.unpack_from(data)
    header = json.loads(data[PREAMBLE.size : PREAMBLE.size + header_length])
    return header, data[PREAMBLE.size + header_length : -4]


def join(header: dict, body: bytes, version: int = FORMAT_VERSION) -> bytes:
    encoded = json.dumps(header).encode()
    encoded += b" " * (-(PREAMBLE.size + len(encoded)) % 64)
    out = PREAMBLE.pack(b"PEDDPGRB", version, len(encoded)) + encoded + body
    return out + struct.pack("<I", zlib.crc32(out))


def array_slice(header: dict, name: str) -> slice:
    offset = 0
    for spec in header["arrays"]:
        nbytes = np.dtype(spec["dtype"]).itemsize * int(np.prod(spec["shape"]))
        if spec["name"] == name:
            return slice(offset, offset + nbytes)
        offset += nbytes + (-nbytes % 64)
    raise KeyError(name)


def test_rewriting_helpers_round_trip(saved, tmp_path):
    """The helpers below rebuild a file the loader accepts, so the rejections are due to the edits."""
    header, body = split(saved[PrioritizedReplayBuffer])
    (tmp_path / "same").write_bytes(join(header, body))
    PrioritizedReplayBuffer.load(tmp_path / "same")


def without_steps(data: bytes) -> bytes:
    """A file as pe_ddpg wrote it before n-step returns: the same, without the steps array."""
    header, body = split(data)
    where = array_slice(header, "steps")
    header["arrays"] = [spec for spec in header["arrays"] if spec["name"] != "steps"]
    return join(header, body[: where.start] + body[where.stop + (-where.stop % 64) :])


@pytest.mark.parametrize("kind", [PrioritizedReplayBuffer, RankPrioritizedReplayBuffer, ReplayBuffer])
def test_a_file_or_pickle_from_before_n_step_returns_reads_with_one_step_per_transition(kind, tmp_path):
    buf = kind(37, (3, 2), 2, seed=5)
    history(buf, np.random.default_rng(6), steps=8)  # every transition one step, as then
    buf.save(tmp_path / "now")
    (tmp_path / "before").write_bytes(without_steps((tmp_path / "now").read_bytes()))
    old = load_buffer(tmp_path / "before")
    assert type(old) is kind
    assert_same_state(state_of(old), state_of(buf))
    assert_same_batch(old.sample(16, beta=0.5), buf.sample(16, beta=0.5))
    # A pickle of then: its state had no steps either.
    rebuild, (cls, arguments, state) = buf.__reduce__()
    old_pickle = rebuild(cls, arguments, {key: value for key, value in state.items() if key != "steps"})
    assert_same_state(state_of(old_pickle), state_of(buf))


def test_a_later_format_version_is_refused(saved, tmp_path):
    header, body = split(saved[ReplayBuffer])
    (tmp_path / "later").write_bytes(join(header, body, version=FORMAT_VERSION + 1))
    message = f"format version {FORMAT_VERSION + 1}; this pe_ddpg reads version {FORMAT_VERSION}"
    with pytest.raises(BufferFileError, match=message):
        ReplayBuffer.load(tmp_path / "later")


def edit_array(data: bytes, name: str, dtype, change) -> bytes:
    header, body = split(data)
    where = array_slice(header, name)
    values = np.frombuffer(body[where], dtype=dtype).copy()
    change(values)
    return join(header, body[: where.start] + values.tobytes() + body[where.stop :])


def edit_header(data: bytes, change) -> bytes:
    header, body = split(data)
    change(header)
    return join(header, body)


UNREACHABLE = {
    "negative priority": lambda d: edit_array(d, "priorities", "<f8", lambda v: v.__setitem__(3, -1.0)),
    "nan priority": lambda d: edit_array(d, "priorities", "<f8", lambda v: v.__setitem__(0, np.nan)),
    "priority above max": lambda d: edit_array(d, "priorities", "<f8", lambda v: v.__setitem__(1, 1e300)),
    "generation zero": lambda d: edit_array(d, "generations", "<i8", lambda v: v.__setitem__(2, 0)),
    "nan transition": lambda d: edit_array(d, "rows", "<f4", lambda v: v.__setitem__(5, np.nan)),
    "terminated flag 0.5": lambda d: edit_array(d, "rows", "<f4", lambda v: v.__setitem__(-1, 0.5)),
    "step count 0": lambda d: edit_array(d, "steps", "<i8", lambda v: v.__setitem__(3, 0)),
    "step count past 2^16": lambda d: edit_array(d, "steps", "<i8", lambda v: v.__setitem__(3, 2**16 + 1)),
    "max priority below 1": lambda d: edit_header(d, lambda h: h["state"].__setitem__("max_priority", 0.5)),
    "size past capacity": lambda d: edit_header(d, lambda h: h["state"].__setitem__("size", 38)),
    "cursor past capacity": lambda d: edit_header(d, lambda h: h["state"].__setitem__("cursor", 37)),
    "negative cursor": lambda d: edit_header(d, lambda h: h["state"].__setitem__("cursor", -1)),
    "zero rng state": lambda d: edit_header(d, lambda h: h["state"].__setitem__("rng_state", [0, 0, 0, 0])),
    "short rng state": lambda d: edit_header(d, lambda h: h["state"].__setitem__("rng_state", [1, 2, 3])),
    "rng word too large": lambda d: edit_header(
        d, lambda h: h["state"].__setitem__("rng_state", [2**64, 1, 1, 1])
    ),
    "missing state field": lambda d: edit_header(d, lambda h: h["state"].pop("cursor")),
    "negative alpha": lambda d: edit_header(d, lambda h: h["arguments"].__setitem__("alpha", -1.0)),
    "unknown argument": lambda d: edit_header(d, lambda h: h["arguments"].__setitem__("gamma", 1.0)),
    "wrong obs shape": lambda d: edit_header(d, lambda h: h["arguments"].__setitem__("obs_shape", [3, 3])),
    "unknown kind": lambda d: edit_header(d, lambda h: h.__setitem__("kind", "Something")),
    "array shape lies": lambda d: edit_header(
        d, lambda h: h["arrays"][1].__setitem__("shape", [h["arrays"][1]["shape"][0] - 1])
    ),
}


@pytest.mark.parametrize("edit", UNREACHABLE)
def test_files_describing_unreachable_states_are_rejected(edit, saved, tmp_path):
    path = tmp_path / "edited"
    path.write_bytes(UNREACHABLE[edit](saved[PrioritizedReplayBuffer]))
    with pytest.raises(BufferFileError):
        PrioritizedReplayBuffer.load(path)


def _edited(field: str, value: object):
    def edit(header: dict) -> bytes:
        part, _, key = field.partition(".")
        if key:
            header[part][key] = value
        else:
            header[part] = value
        return json.dumps(header).encode()
    return edit


def _first_array(key: str, value: object):
    def edit(header: dict) -> bytes:
        header["arrays"][0][key] = value
        return json.dumps(header).encode()
    return edit


DEEP = b"[" * 100_000 + b"]" * 100_000

# Headers with a valid checksum that no save() writes: each must be a BufferFileError naming the file, never a
# MemoryError, RecursionError or another exception from deeper down.
HOSTILE_HEADERS = [
    ("capacity 1e15", _edited("arguments.capacity", 10**15), "describes a buffer too large for memory"),
    ("capacity past 64 bits", _edited("arguments.capacity", 10**30), "capacity is too large"),
    ("observations past 64 bits", _edited("arguments.obs_shape", [10**12, 10**12]),
     "describes a buffer too large for memory"),
    ("nested 100,000 deep", lambda header: DEEP, "its header is nested too deeply"),
    ("nested deep inside", lambda header: json.dumps({**header, "state": "?"}).encode().replace(b'"?"', DEEP),
     "its header is nested too deeply"),
    ("a list", lambda header: b"[1, 2]", "the header is not a mapping with a list of arrays"),
    ("not UTF-8", lambda header: b'{"kind": "\xff"}', "UnicodeDecodeError"),
    ("a kind that is a list", _edited("kind", ["x"]), "unknown buffer kind ['x']"),
    ("a kind with escape codes", _edited("kind", "\x1b[31mred\nline"), r"unknown buffer kind '\x1b[31mred\nline'"),
    ("arguments that are a list", _edited("arguments", [1]), "the header's arguments are not a mapping"),
    ("an argument the constructor lacks", _edited("arguments.seed", 3), "multiple values for keyword argument 'seed'"),
    ("an object dtype", _first_array("dtype", "|O"), "has the dtype '|O', not one the engine stores"),
    ("a shape past 64 bits", _first_array("shape", [2**40, 2**40]), "truncated inside the array"),
    ("a negative shape", _first_array("shape", [-1, 4]), "has the shape [-1, 4], not a list of whole numbers"),
    ("an array entry that is text", lambda header: json.dumps({**header, "arrays": ["rows"]}).encode(),
     "an array's entry is not a mapping with a name"),
    ("a max priority as text", _edited("state.max_priority", "high"), "a number max_priority"),
    ("an RNG state as a mapping", _edited("state.rng_state", {"a": 1}), "four whole numbers rng_state"),
]


@pytest.mark.parametrize(("edit", "message"), [case[1:] for case in HOSTILE_HEADERS],
                         ids=[case[0] for case in HOSTILE_HEADERS])
def test_a_hostile_header_is_a_buffer_file_error_naming_the_file(saved, tmp_path, edit, message):
    header, body = split(saved[PrioritizedReplayBuffer])
    encoded = edit(header)
    encoded += b" " * (-(PREAMBLE.size + len(encoded)) % 64)
    data = PREAMBLE.pack(b"PEDDPGRB", FORMAT_VERSION, len(encoded)) + encoded + body
    path = tmp_path / "hostile.bin"
    path.write_bytes(data + struct.pack("<I", zlib.crc32(data)))
    for load in (load_buffer, PrioritizedReplayBuffer.load):
        with pytest.raises(BufferFileError) as refused:
            load(path)
        text = str(refused.value)
        assert text.startswith(f"{path}: ") and message in text and text.isprintable(), text
