"""The FMU state's serialised form (fmi2SerializeFMUstate): data only, never pickle.

``STATE_MAGIC``, then two little-endian uint32 (format version ``STATE_VERSION``, length L of the
header), an L-byte UTF-8 JSON header (core hash, N, B, number of Reals, life-cycle mode, time, the
string/integer/boolean parameters, the PCG64 state as integers), the flat float64 buffer of every
Real variable ('<f8', by value reference) and a 32-byte BLAKE2b digest of all the bytes before it (a
changed bit anywhere is refused, as checkpoints' checksums do). Deserialising checks the digest,
then parses and checks every field (:func:`parse_state_bytes`); the slave re-validates a stepping
state's parameters and state as fmi2ExitInitializationMode does.
"""

from __future__ import annotations

import hashlib
import json
import struct

import numpy as np

from .variables import ATTR_TYPES

STATE_MAGIC = b"optocool-fmu-state\n"
STATE_VERSION = 2
STATE_HEAD = struct.Struct("<II")
#: bytes of the BLAKE2b digest that ends a serialised state (of every byte before it)
STATE_DIGEST = 32
MODES = ("instantiated", "init", "step", "terminated")
META_KEYS = {"core_hash", "n_modes", "batch_size", "n_real", "mode", "time", "attrs", "rng"}
RNG_KEYS = {"bit_generator", "state", "has_uint32", "uinteger"}


def state_bytes(meta: dict, r: np.ndarray) -> bytes:
    """The serialised state of header ``meta`` and Real buffer ``r``."""
    head = json.dumps(meta, allow_nan=False, sort_keys=True).encode("utf-8")
    data = (
        STATE_MAGIC + STATE_HEAD.pack(STATE_VERSION, len(head)) + head + np.ascontiguousarray(r, dtype="<f8").tobytes()
    )
    return data + hashlib.blake2b(data, digest_size=STATE_DIGEST).digest()


def rng_meta(rng: np.random.Generator | None) -> dict | None:
    """A PCG64 generator's state as the header's integers (None: no generator)."""
    if rng is None:
        return None
    st = rng.bit_generator.state
    return {
        "bit_generator": st["bit_generator"],
        "state": dict(st["state"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def rng_from_meta(meta: dict | None) -> np.random.Generator | None:
    """The generator of a (checked) header's ``rng`` entry."""
    if meta is None:
        return None
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": dict(meta["state"]),
        "has_uint32": meta["has_uint32"],
        "uinteger": meta["uinteger"],
    }
    return rng


def is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_state_meta(meta, n_modes: int, batch: int, core_hash: str) -> None:
    """Check the header of an FMU state (types, ranges, and that it belongs to this build).

    Raises ValueError (or KeyError/TypeError for a wrong structure) naming the first problem."""
    if not isinstance(meta, dict) or set(meta) != META_KEYS:
        raise ValueError(
            f"header keys {sorted(meta) if isinstance(meta, dict) else type(meta).__name__}, "
            f"expected {sorted(META_KEYS)}"
        )
    if meta["core_hash"] != core_hash:
        raise ValueError(
            f"it was saved by an FMU built from optocool_plant {meta['core_hash']!r}, "
            f"this FMU is built from {core_hash!r}"
        )
    for k, want in (("n_modes", n_modes), ("batch_size", batch)):
        if meta[k] != want or not is_int(meta[k]):
            raise ValueError(f"{k} = {meta[k]!r}, this FMU has {want}")
    if not is_int(meta["n_real"]) or meta["n_real"] < 0:
        raise ValueError(f"n_real = {meta['n_real']!r}: must be an integer >= 0")
    if meta["mode"] not in MODES:
        raise ValueError(f"mode = {meta['mode']!r}: must be one of {MODES}")
    t = meta["time"]
    if not (isinstance(t, (int, float)) and not isinstance(t, bool) and np.isfinite(t)):
        raise ValueError(f"time = {t!r}: must be a finite number")
    attrs = meta["attrs"]
    if not isinstance(attrs, dict) or set(attrs) != set(ATTR_TYPES):
        raise ValueError(f"attrs must have exactly the keys {sorted(ATTR_TYPES)}")
    for k, typ in ATTR_TYPES.items():
        v = attrs[k]
        if type(v) is not typ:
            raise ValueError(f"attrs.{k} = {v!r}: must be of type {typ.__name__}")
    rng = meta["rng"]
    if rng is not None:
        if not isinstance(rng, dict) or set(rng) != RNG_KEYS or rng["bit_generator"] != "PCG64":
            raise ValueError("rng: must be a PCG64 state {bit_generator, state, has_uint32, uinteger}")
        st = rng["state"]
        if not isinstance(st, dict) or set(st) != {"state", "inc"}:
            raise ValueError("rng.state: must have exactly the keys 'state' and 'inc'")
        for k, v, top in (
            ("state.state", st["state"], 2**128),
            ("state.inc", st["inc"], 2**128),
            ("has_uint32", rng["has_uint32"], 2),
            ("uinteger", rng["uinteger"], 2**32),
        ):
            if not (is_int(v) and 0 <= v < top):
                raise ValueError(f"rng.{k} = {v!r}: must be an integer in [0, {top})")


def parse_state_bytes(data: bytes, n_modes: int, batch: int, core_hash: str) -> dict:
    """Decode serialised FMU state bytes (see the module docstring) into the in-memory state.

    Data only: JSON and float64, nothing is executed. Raises ValueError naming the first problem."""

    def bad(why):
        return ValueError(f"FMU state rejected: {why}")

    if not isinstance(data, (bytes, bytearray)):
        raise bad(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    n0 = len(STATE_MAGIC) + STATE_HEAD.size
    if len(data) < n0 or not data.startswith(STATE_MAGIC):
        raise bad(f"not an optocool FMU state ({len(data)} bytes, no {STATE_MAGIC!r} header)")
    version, n_head = STATE_HEAD.unpack_from(data, len(STATE_MAGIC))
    if version != STATE_VERSION:
        raise bad(f"format version {version}, this FMU reads version {STATE_VERSION}")
    body_end = len(data) - STATE_DIGEST
    if n0 + n_head > body_end:
        raise bad(f"header length {n_head} exceeds the {len(data)} bytes given (truncated?)")
    if hashlib.blake2b(data[:body_end], digest_size=STATE_DIGEST).digest() != data[body_end:]:
        raise bad("checksum mismatch: the bytes were changed or truncated after fmi2SerializeFMUstate")

    def no_constants(c):
        raise ValueError(f"non-finite number {c} in the header")

    try:
        meta = json.loads(data[n0 : n0 + n_head].decode("utf-8"), parse_constant=no_constants)
        check_state_meta(meta, n_modes, batch, core_hash)
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError) as e:
        raise bad(f"bad header: {e}") from None
    body = data[n0 + n_head : body_end]
    if len(body) != 8 * meta["n_real"]:
        raise bad(
            f"{len(body)} bytes of Real values, the header announces {8 * meta['n_real']} "
            f"({meta['n_real']} Reals x 8 bytes; truncated?)"
        )
    return {"meta": meta, "r": np.frombuffer(body, dtype="<f8").astype(np.float64)}
