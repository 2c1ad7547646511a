"""Replaying a recorded run: the recorded chunks fed to a fresh learner in the recorded batches
(the update manifests say which chunks, in which order), and each update's weights compared with
the checksum the live learner published. Equal checksums mean the run was reproduced exactly."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from moddec.common.batch import concat_batches
from moddec.common.recording.mcap_file import RecordingError, read_all
from moddec.common.stack.observation import LAYOUT, LAYOUT_VERSION
from moddec.common.wire.messages import WireError, decode, decode_chunk
from moddec.learner.service import learner_weights
from moddec.learner.trainer import Trainer, TrainConfig


@dataclass
class ReplayResult:
    updates: int
    matched: int
    missing_chunks: int
    first_mismatch: int | None


def recording_files(path: Path) -> list[Path]:
    path = Path(path)
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    if not files:
        raise RecordingError(f"{path}: no .mcap recordings")
    return files


def replay(recording: Path, cfg: TrainConfig, progress=None) -> ReplayResult:
    chunks: dict[tuple, bytes] = {}
    updates: list[dict] = []
    for f in recording_files(recording):
        for _, channel, msg in read_all(f, {"/traj/chunk", "/updates"}).messages:
            if channel.topic == "/updates":
                updates.append(decode(msg.data, "update"))
                continue
            try:
                c = decode_chunk(msg.data, LAYOUT.size, LAYOUT_VERSION)
            except WireError:
                continue  # the live learner rejected it too
            chunks.setdefault((c.id.actor, c.id.incarnation, c.id.seq), msg.data)  # the first, as the learner kept
    updates.sort(key=lambda u: u["version"])
    if updates and updates[0]["version"] != 1:
        raise RecordingError(f"{recording}: the recording starts at update {updates[0]['version']}; replay needs a run "
                             "recorded from its first update")
    trainer = Trainer(cfg).prepare()
    matched, missing, first_bad = 0, 0, None
    try:
        for u in updates:
            keys = [tuple(k) for k in u["chunks"]]
            if any(k not in chunks for k in keys):
                missing += sum(k not in chunks for k in keys)
                break
            decoded = [decode_chunk(chunks[k], LAYOUT.size, LAYOUT_VERSION) for k in keys]
            trainer.learn(concat_batches([c.batch for c in decoded]), [e for c in decoded for e in c.episodes])
            checksum, _ = learner_weights(trainer.learner, "replay", u["version"])
            if checksum == u["checksum"]:
                matched += 1
            elif first_bad is None:
                first_bad = u["version"]
            if progress is not None:
                progress.update(1)
    finally:
        trainer.close()
    return ReplayResult(len(updates), matched, missing, first_bad)
