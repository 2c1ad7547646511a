"""Whether a message that arrived on a key is one this run accepts: what the recorder (and anyone
who stores or forwards messages) checks before believing a payload.

A message is accepted only if it decodes as its kind, matches its schema in ``proto/`` field by field,
belongs to this run, and says of its sender what its key says: a chunk or heartbeat on
``traj/<actor>`` or ``heartbeat/<actor>`` must name that actor (else ``key_mismatch``). Chunks are
also checked the way the learner checks them (shapes, finiteness, masks), weights by their checksum.
Every refusal is a ``WireError`` whose ``reason`` is one short word.
"""

from __future__ import annotations

from functools import lru_cache

import msgpack
from jsonschema import Draft202012Validator

from moddec.common.proto import schema
from moddec.common.wire.messages import MAX_MESSAGE_BYTES, WireError, decode, decode_chunk, policy_from_weights

# the key segment (moddec/<run>/<segment>/<name>) whose <name> a message of that kind must carry as its sender
SENDER_FIELD = {"traj_chunk": ("traj", "actor"), "heartbeat": ("heartbeat", "actor")}


@lru_cache(maxsize=None)
def _validator(kind: str) -> Draft202012Validator:
    return Draft202012Validator(schema(f"{kind}.v1.schema.json"))


def sender_of(key: str, segment: str) -> str | None:
    """``<name>`` of ``moddec/<run>/<segment>/<name>``, or None when the key is not of that form."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == "moddec" and parts[2] == segment and parts[3]:
        return parts[3]
    return None


def check_message(kind: str, payload: bytes, key: str, run: str, obs_size: int, layout_version: str,
                  max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """The decoded message if this run accepts it from ``key``; a WireError naming the reason if not."""
    msg = decode(payload, kind, max_bytes)
    # jsonschema knows no bytes type: decode keeps msgpack bin fields as bytes, which the schemas leave untyped
    error = next(iter(sorted(_validator(kind).iter_errors(msg), key=lambda e: list(e.path))), None)
    if error is not None:
        where = "/".join(str(p) for p in error.path) or "(top level)"
        raise WireError("invalid", f"{kind} does not match its schema at {where}: {error.message[:120]}")
    if msg["run"] != run:
        raise WireError("other_run", f"{kind} of run {msg['run']!r}, this is run {run!r}")
    if kind in SENDER_FIELD:
        segment, field = SENDER_FIELD[kind]
        sender = sender_of(key, segment)
        if sender is None or sender != msg[field]:
            raise WireError("key_mismatch", f"{kind} says {field} {msg[field]!r} but came on key {key!r}")
    if kind == "traj_chunk":
        decode_chunk(payload, obs_size, layout_version, max_bytes)
    elif kind == "weights":
        policy_from_weights(msg, layout_version)
    return msg


def rejected_record(run: str, key: str, channel: str, error: Exception, payload: bytes, t: float) -> bytes:
    """What the recorder keeps of a refused message: the raw bytes and why (``proto/rejected.v1``)."""
    reason = error.reason if isinstance(error, WireError) else "internal"
    return msgpack.packb({"v": 1, "type": "rejected", "run": run, "key": key, "channel": channel, "reason": reason,
                          "detail": str(error)[:500], "payload": payload, "time": t}, use_bin_type=True)
