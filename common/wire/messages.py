"""The wire format: msgpack maps whose fields are those of the schemas in ``proto/`` (the schema
files are the single source of truth for which fields a message must carry). Arrays travel as raw
little-endian bytes. Decoding never trusts its input: every refusal is a ``WireError`` whose
``reason`` is one short word the learner counts by (malformed, oversized, wrong_type,
wrong_version, invalid, non_finite, checksum). No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import msgpack
import numpy as np

from moddec.common.algorithms import get_algorithm
from moddec.common.batch import Batch
from moddec.common.models.acting import ActingPolicy
from moddec.common.models.mlp import NetConfig
from moddec.common.models.normalizer import RunningNorm
from moddec.common.proto import schema

WIRE_VERSION = 1
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
MAX_INT = 2 ** 53           # counters and versions above this are refused (no overflow anywhere downstream)
TYPES = ("traj_chunk", "weights", "heartbeat", "learner_status", "watchdog_status", "recorder_status", "command", "event", "update", "ack")


class WireError(ValueError):
    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@lru_cache(maxsize=None)
def required_fields(kind: str) -> tuple[str, ...]:
    return tuple(schema(f"{kind}.v{WIRE_VERSION}.schema.json")["required"])


# ---- arrays ---------------------------------------------------------------------------------------
def pack_array(a: np.ndarray, dtype: str) -> dict:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


_ARRAY_FIELDS = frozenset(("dtype", "shape", "data"))


@lru_cache(maxsize=None)
def _dtype(name: str) -> np.dtype:
    return np.dtype(name)


def unpack_array(d, name: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """The array in ``d``, which must have this dtype and shape (None: any length on that axis); a
    read-only view of the message's bytes, never a copy."""
    if not isinstance(d, dict) or d.keys() != _ARRAY_FIELDS:
        raise WireError("invalid", f"field {name!r} is not an array map {{dtype, shape, data}}")
    if d["dtype"] != dtype:
        raise WireError("invalid", f"field {name!r} has dtype {d['dtype']!r}, expected {dtype!r}")
    got = d["shape"]
    if not isinstance(got, list) or len(got) != len(shape) or not all(isinstance(n, int) and n >= 0 for n in got):
        raise WireError("invalid", f"field {name!r} has shape {got!r}, expected {len(shape)} dimensions")
    count = 1
    for axis, n in enumerate(got):
        want = shape[axis]
        if want is not None and n != want:
            raise WireError("invalid", f"field {name!r} has {n} entries on axis {axis}, expected {want}")
        count *= n
    dt, data = _dtype(dtype), d["data"]
    if not isinstance(data, bytes) or len(data) != count * dt.itemsize:
        raise WireError("invalid", f"field {name!r}: {len(data) if isinstance(data, bytes) else 'no'} bytes "
                                   f"for shape {got} of {dtype}")
    a = np.frombuffer(data, dtype=dt).reshape(got)
    if dt.kind == "f" and not np.isfinite(a).all():
        raise WireError("non_finite", f"field {name!r} contains NaN or infinity")
    return a


# ---- envelope -------------------------------------------------------------------------------------
def message(kind: str, run: str, **fields) -> dict:
    return {"v": WIRE_VERSION, "type": kind, "run": run, **fields}


def encode(msg: dict) -> bytes:
    data = msgpack.packb(msg, use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{msg.get('type')} message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return data


def decode(payload: bytes, kind: str, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """The message map, checked for size, encoding, type, version and required fields."""
    if kind not in TYPES:
        raise ValueError(f"unknown message type {kind!r}; known: {', '.join(TYPES)}")
    if len(payload) > max_bytes:
        raise WireError("oversized", f"{len(payload)}-byte message exceeds the {max_bytes}-byte limit")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=max_bytes)
    except Exception as e:  # msgpack raises several types for damaged input
        raise WireError("malformed", f"not a msgpack message ({type(e).__name__}: {str(e)[:80]})") from None
    if not isinstance(msg, dict):
        raise WireError("malformed", f"message is a msgpack {type(msg).__name__}, not a map")
    if msg.get("type") != kind:
        raise WireError("wrong_type", f"message type {msg.get('type')!r}, expected {kind!r}")
    if msg.get("v") != WIRE_VERSION:
        raise WireError("wrong_version", f"{kind} schema version {msg.get('v')!r}; this moddec reads version {WIRE_VERSION}")
    missing = [f for f in required_fields(kind) if f not in msg]
    if missing:
        raise WireError("invalid", f"{kind} message lacks field(s) {', '.join(missing)}")
    return msg


def _int(msg: dict, name: str, minimum: int = 0) -> int:
    x = msg[name]
    if not isinstance(x, int) or isinstance(x, bool) or not minimum <= x <= MAX_INT:
        raise WireError("invalid", f"field {name!r} must be an integer in [{minimum}, 2**53], got {x!r}")
    return x


def _str(msg: dict, name: str) -> str:
    x = msg[name]
    if not isinstance(x, str) or not x:
        raise WireError("invalid", f"field {name!r} must be a non-empty string, got {x!r}")
    return x


# ---- trajectory chunks ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ChunkId:
    actor: str
    incarnation: str
    seq: int

    def as_list(self) -> list:
        return [self.actor, self.incarnation, self.seq]


@dataclass
class TrajChunk:
    run: str
    id: ChunkId
    episode: int
    policy_version: int
    algo: str
    scenario: str
    layout_version: str
    batch: Batch
    episodes: list[dict]


def encode_chunk(chunk: TrajChunk) -> bytes:
    b = chunk.batch
    decisions = get_algorithm(chunk.algo).acts_through_stack  # the actions are decisions: they travel with their masks
    rows = np.flatnonzero(b.dones)
    reasons = [[int(t), b.reasons[t]] for t in range(len(b.obs)) if b.reasons[t]]
    return encode(message(
        "traj_chunk", chunk.run, actor=chunk.id.actor, incarnation=chunk.id.incarnation, seq=chunk.id.seq,
        episode=chunk.episode, policy_version=chunk.policy_version, algo=chunk.algo, scenario=chunk.scenario,
        layout_version=chunk.layout_version, obs=pack_array(b.obs, "<f4"),
        actions=pack_array(b.actions, "<i4" if decisions else "<f4"), log_prob=pack_array(b.log_prob, "<f4"),
        masks=pack_array(np.concatenate(b.masks, axis=1), "|u1") if decisions else None,
        head_sizes=[m.shape[1] for m in b.masks] if decisions else None,
        decided=pack_array(b.decided, "|u1") if b.decided is not None else None,
        controls=pack_array(b.controls, "<f4"), segment_start=pack_array(b.segment_start, "<i4"),
        dones=pack_array(b.dones, "|u1"), terminated=pack_array(b.terminated, "|u1"), reasons=reasons,
        final_obs_rows=pack_array(rows, "<i4"), final_obs=pack_array(b.final_obs[rows], "<f4"),
        episodes=chunk.episodes))


def decode_chunk(payload: bytes, obs_size: int, layout_version: str, max_bytes: int = MAX_MESSAGE_BYTES) -> TrajChunk:
    """A validated chunk; anything wrong with it, however unforeseen, is a WireError."""
    try:
        return _decode_chunk(payload, obs_size, layout_version, max_bytes)
    except WireError:
        raise
    except Exception as e:  # a message crafted past the checks above must not kill a reader
        raise WireError("invalid", f"chunk rejected ({type(e).__name__}: {str(e)[:80]})") from None


def _decode_chunk(payload: bytes, obs_size: int, layout_version: str, max_bytes: int) -> TrajChunk:
    msg = decode(payload, "traj_chunk", max_bytes)
    if msg["layout_version"] != layout_version:
        raise WireError("wrong_version", f"chunk observation layout {msg['layout_version']!r}, the learner uses {layout_version!r}")
    algo = msg["algo"]
    try:
        algorithm = get_algorithm(algo)
    except ValueError as e:
        raise WireError("invalid", f"chunk: {e}") from None
    if not algorithm.has_rollouts:
        raise WireError("invalid", f"chunk algo {algo!r} collects no experience")
    cid = ChunkId(_str(msg, "actor"), _str(msg, "incarnation"), _int(msg, "seq"))
    obs = unpack_array(msg["obs"], "obs", "<f4", (None, obs_size))
    n = len(obs)
    if n == 0:
        raise WireError("invalid", "chunk has no steps")
    decisions = algorithm.acts_through_stack
    if decisions:
        sizes = msg["head_sizes"]
        if not isinstance(sizes, list) or not sizes or not all(isinstance(k, int) and k > 0 for k in sizes):
            raise WireError("invalid", f"decision chunk head_sizes {sizes!r} invalid")
        actions = unpack_array(msg["actions"], "actions", "<i4", (n, len(sizes)))
        if (actions < 0).any() or (actions >= np.array(sizes)).any():
            raise WireError("invalid", "decision index outside its head")
        flat = unpack_array(msg["masks"], "masks", "|u1", (n, sum(sizes))).astype(bool)
        offsets = np.cumsum([0, *sizes])
        # every step's taken decision allowed by its mask, all heads in one lookup into the flat masks
        if not flat[np.arange(n)[:, None], actions + offsets[:-1]].all():
            raise WireError("invalid", "a chunk step took a masked decision")
        masks = [flat[:, offsets[k]:offsets[k + 1]] for k in range(len(sizes))]
        lp_cols = len(sizes)
        decided = msg.get("decided")
        if decided is not None:  # (a decision held from the previous chunk may open this one)
            decided = unpack_array(decided, "decided", "|u1", (n,)).astype(bool)
    else:
        if msg["masks"] is not None or msg["head_sizes"] is not None or msg.get("decided") is not None:
            raise WireError("invalid", "a chunk of controls carries no decision masks, head sizes or decision ticks")
        decided = None
        actions = unpack_array(msg["actions"], "actions", "<f4", (n, 2))
        masks, lp_cols = None, 2
    log_prob = unpack_array(msg["log_prob"], "log_prob", "<f4", (n, lp_cols))
    controls = unpack_array(msg["controls"], "controls", "<f4", (n, 2))
    if (np.abs(controls) > 1.0).any():
        raise WireError("invalid", "control outside [-1, 1]")
    starts = unpack_array(msg["segment_start"], "segment_start", "<i4", (None,))
    if len(starts) == 0 or starts[0] != 0 or (np.diff(starts) <= 0).any() or starts[-1] >= n:
        raise WireError("invalid", f"segment_start {starts[:8].tolist()} must rise from 0 within {n} steps")
    dones = unpack_array(msg["dones"], "dones", "|u1", (n,)).astype(bool)
    terminated = unpack_array(msg["terminated"], "terminated", "|u1", (n,)).astype(bool)
    if not dones[-1] or (terminated & ~dones).any():
        raise WireError("invalid", "a chunk's last step must end its segment and terminated steps must be done")
    rows = unpack_array(msg["final_obs_rows"], "final_obs_rows", "<i4", (None,))
    if not np.array_equal(rows, np.flatnonzero(dones)):
        raise WireError("invalid", "final_obs_rows must list exactly the done rows")
    final_rows = unpack_array(msg["final_obs"], "final_obs", "<f4", (len(rows), obs_size))
    final = obs.copy()  # rows that are not done never use final_obs: any finite value serves
    final[rows] = final_rows
    reasons = [""] * n
    if not isinstance(msg["reasons"], list):
        raise WireError("invalid", "reasons must be a list of [row, reason]")
    for item in msg["reasons"]:
        if not (isinstance(item, list) and len(item) == 2 and isinstance(item[0], int) and 0 <= item[0] < n
                and isinstance(item[1], str)):
            raise WireError("invalid", f"reason entry {item!r} is not [row, text]")
        reasons[item[0]] = item[1]
    if not isinstance(msg["episodes"], list) or not all(isinstance(e, dict) for e in msg["episodes"]):
        raise WireError("invalid", "episodes must be a list of metric maps")
    try:
        # obs, log_prob, controls and final (obs with the final rows) were checked finite above
        batch = Batch(obs, actions.astype(np.int64) if decisions else actions, log_prob, controls,
                      starts.astype(np.int64), dones, terminated, reasons, final, masks, decided, finite=True)
    except ValueError as e:
        raise WireError("invalid", str(e)) from None
    return TrajChunk(msg["run"], cid, _int(msg, "episode"), _int(msg, "policy_version"), algo, str(msg["scenario"]),
                     msg["layout_version"], batch, msg["episodes"])


# ---- weights ---------------------------------------------------------------------------------------
def _weights_digest(tensors: dict[str, bytes], mean: bytes, m2: bytes) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(tensors[name])
    h.update(mean)
    h.update(m2)
    return h.hexdigest()


def weights_message(run: str, version: int, algo: str, params: dict[str, np.ndarray], norm: RunningNorm, net: NetConfig,
                    obs_size: int, head_sizes: tuple[int, ...], layout_version: str, training: str | None = None) -> dict:
    """``params``: the policy network's parameters by their ``state_dict`` names
    (``moddec.common.models.acting.module_params``)."""
    tensors = {k: pack_array(v, "<f4") for k, v in params.items()}
    mean, m2 = pack_array(norm.mean, "<f8"), pack_array(norm.m2, "<f8")
    digest = _weights_digest({k: t["data"] for k, t in tensors.items()}, mean["data"], m2["data"])
    return message("weights", run, version=version, algo=algo, layout_version=layout_version, obs_size=obs_size,
                   head_sizes=list(head_sizes), net={"hidden": list(net.hidden), "activation": net.activation},
                   tensors=tensors, norm={"count": norm.count, "clip": norm.clip, "mean": mean, "m2": m2}, checksum=digest,
                   **({"training": training} if training else {}))


def policy_from_weights(msg: dict, layout_version: str, seed: int = 0) -> ActingPolicy:
    """An acting policy from a decoded weights message; refuses a checksum mismatch or another
    layout, and turns anything else wrong with it into a WireError."""
    try:
        return _policy_from_weights(msg, layout_version, seed)
    except WireError:
        raise
    except Exception as e:
        raise WireError("invalid", f"weights rejected ({type(e).__name__}: {str(e)[:80]})") from None


def _policy_from_weights(msg: dict, layout_version: str, seed: int) -> ActingPolicy:
    if msg["layout_version"] != layout_version:
        raise WireError("wrong_version", f"weights for observation layout {msg['layout_version']!r}, this actor uses {layout_version!r}")
    obs_size, sizes = _int(msg, "obs_size", 1), tuple(msg["head_sizes"])
    tensors = msg["tensors"]
    if not isinstance(tensors, dict):
        raise WireError("invalid", "weights tensors must be a map")
    for k, t in tensors.items():
        if not isinstance(t, dict) or not isinstance(t.get("data"), bytes):
            raise WireError("invalid", f"weights tensor {k!r} is not an array map")
    norm_msg = msg["norm"]
    digest = _weights_digest({k: t["data"] for k, t in tensors.items()}, norm_msg["mean"]["data"], norm_msg["m2"]["data"])
    if digest != msg["checksum"]:
        raise WireError("checksum", f"weights version {msg.get('version')}: checksum mismatch")
    try:
        net = NetConfig(hidden=tuple(msg["net"]["hidden"]), activation=msg["net"]["activation"])
        algorithm = get_algorithm(msg["algo"])
        if not all(isinstance(n, int) and n > 0 for n in sizes):
            raise WireError("invalid", f"weights head_sizes {list(sizes)} are not positive integers")
        shapes = algorithm.param_shapes(obs_size, sizes, net)
        if set(shapes) != set(tensors):
            raise WireError("invalid", f"weights tensors {sorted(tensors)} do not match the policy's {sorted(shapes)}")
        params = {k: unpack_array(tensors[k], k, "<f4", shapes[k]) for k in shapes}
    except (KeyError, TypeError, ValueError) as e:
        raise WireError("invalid", f"weights message: {e}") from None
    norm = RunningNorm(obs_size, float(norm_msg["clip"]))
    norm.count = int(norm_msg["count"])
    norm.mean = unpack_array(norm_msg["mean"], "norm.mean", "<f8", (obs_size,)).copy()
    norm.m2 = unpack_array(norm_msg["m2"], "norm.m2", "<f8", (obs_size,)).copy()
    return ActingPolicy(algorithm, params, sizes, net, norm, seed=seed, version=_int(msg, "version"))


# ---- acknowledgements ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Ack:
    """One actor incarnation's marks in an ack message: every seq up to ``received`` has arrived,
    every seq up to ``durable`` is done with and checkpointed (-1: none)."""
    received: int
    durable: int


def ack_message(run: str, training: str, streams: dict[tuple[str, str], Ack], final: bool) -> dict:
    return message("ack", run, training=training, final=final,
                   streams=[[a, i, m.received, m.durable] for (a, i), m in streams.items()], time=now())


def decode_acks(payload: bytes, run: str, actor: str) -> tuple[str, bool, dict[str, Ack]]:
    """(training, final, {incarnation: Ack}) for ``actor`` from an ack message of ``run``; a WireError
    for anything malformed (an actor forgets chunks only on an acknowledgement it could read)."""
    msg = decode(payload, "ack")
    if msg["run"] != run:
        raise WireError("other_run", f"acks of run {msg['run']!r}, this is run {run!r}")
    training, final, streams = _str(msg, "training"), msg["final"], msg["streams"]
    if not isinstance(final, bool) or not isinstance(streams, list):
        raise WireError("invalid", "ack fields final (boolean) and streams (array) malformed")
    out = {}
    for entry in streams:
        if not (isinstance(entry, list) and len(entry) == 4 and all(isinstance(x, str) for x in entry[:2])
                and all(isinstance(x, int) and not isinstance(x, bool) and -1 <= x <= MAX_INT for x in entry[2:])):
            raise WireError("invalid", f"ack entry {str(entry)[:80]} is not [actor, incarnation, received, durable]")
        if entry[0] == actor:
            out[entry[1]] = Ack(entry[2], entry[3])
    return training, final, out


def command_callback(handlers: dict[str, Callable[[], object]], log) -> Callable:
    """A Zenoh callback for a control key: runs ``handlers[command]()`` for a valid command; a bad
    message or an unknown command is logged and ignored."""
    def callback(sample) -> None:
        try:
            cmd = decode(sample.payload.to_bytes(), "command")
        except WireError as e:
            log.warning("ignoring command: %s", e)
            return
        handler = handlers.get(cmd["command"])
        if handler is None:
            log.warning("ignoring command %r", cmd["command"])
            return
        log.info("command %s received", cmd["command"])
        handler()
    return callback


def now() -> float:
    return time.time()
