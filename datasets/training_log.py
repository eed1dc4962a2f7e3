"""Training runs in MCAP: one block message per batch step with arrays for all envs, plus episode summaries.

Millions of training episodes cannot each get a file: a training worker writes one file,

    /train/block      racing.ArrayBlock: named arrays [N, ...] of one batch step (never one message per env)
    /train/episodes   racing.EpisodeSummary: one per finished episode (return, outcome, lap times)

and the indexer turns every episode summary into a ``rollouts`` row and its lap times into
``laps`` rows; the per-step arrays stay in the blocks. What is logged is a policy
(:class:`TrainingLogPolicy`): every batch step (default), every k-th, or episode summaries only.
Episode summaries are written between chunk flushes, so they never share a chunk with the blocks.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import foxglove
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from datasets import schemas
from datasets.contract import TRAIN_TOPICS
from datasets.writer import RUN_METADATA, RolloutInfo, write_options


class TrainingLogPolicy(BaseModel):
    """What a training run logs (a field of the training config, swept like any other)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    blocks: Literal["every_step", "every_k", "none"] = "every_step"
    """Per-step batch arrays: every batch step, every k-th, or none (episode summaries only)."""
    every_k: int = Field(10, ge=1)
    flush_every_s: float = Field(1.0, gt=0)
    """Wall-clock seconds between chunk flushes (what a killed worker can lose)."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"


class TrainingLogger:
    """One MCAP file of a training worker."""

    def __init__(self, path: str | Path, info: RolloutInfo, *, policy: TrainingLogPolicy | None = None,
                 attachments: dict[str, tuple[str, bytes]] | None = None) -> None:
        self.policy = policy or TrainingLogPolicy()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.context = foxglove.Context()
        options = write_options(compression=self.policy.compression, chunk_size=4 << 20)
        self.writer = foxglove.open_mcap(str(self.path), allow_overwrite=True, context=self.context, writer_options=options)
        self.writer.write_metadata(RUN_METADATA, info.record())
        for name, (media_type, data) in (attachments or {}).items():
            self.writer.attach(log_time=0, create_time=0, name=name, media_type=media_type, data=data)
        fds = schemas.FILE_DESCRIPTOR_SET
        self.blocks = foxglove.Channel(TRAIN_TOPICS["block"], message_encoding="protobuf", context=self.context,
                                       schema=foxglove.Schema(name="racing.ArrayBlock", encoding="protobuf", data=fds))
        self.episodes = foxglove.Channel(TRAIN_TOPICS["episodes"], message_encoding="protobuf", context=self.context,
                                         schema=foxglove.Schema(name="racing.EpisodeSummary", encoding="protobuf", data=fds))
        self._pending: list[tuple[bytes, int]] = []
        self._episode_index = 0
        self._started_ns = time.monotonic_ns()
        self._last_flush = time.monotonic()

    def _t_ns(self) -> int:
        return time.monotonic_ns() - self._started_ns

    def log_batch(self, batch_step: int, arrays: dict[str, np.ndarray]) -> bool:
        """Log one batch step (if the policy wants it); True when it was written."""
        p = self.policy
        wanted = p.blocks == "every_step" or (p.blocks == "every_k" and batch_step % p.every_k == 0)
        if wanted:
            n = next(iter(arrays.values())).shape[0] if arrays else 0
            block = schemas.ArrayBlock(step=batch_step, t_ns=self._t_ns(), num_envs=n)
            for name, values in arrays.items():
                values = np.ascontiguousarray(values)
                block.arrays.add(name=name, dtype=values.dtype.str, shape=list(values.shape), data=values.tobytes())
            self.blocks.log(block.SerializeToString(), log_time=block.t_ns)
        self._maybe_flush()
        return wanted

    def log_episodes(self, batch_step: int, env_index: np.ndarray, episode_return: np.ndarray, length_steps: np.ndarray,
                     outcome: list[str], crash_reason: list[str], gates_passed: np.ndarray,
                     lap_times_s: list[list[float]], max_speed_mps: np.ndarray) -> None:
        """Summaries of the episodes that ended in ``batch_step`` (written at the next flush)."""
        t_ns = self._t_ns()
        for k in range(len(env_index)):
            summary = schemas.EpisodeSummary(
                t_ns=t_ns, batch_step=batch_step, env_index=int(env_index[k]), episode_index=self._episode_index,
                episode_return=float(episode_return[k]), length_steps=int(length_steps[k]), outcome=outcome[k],
                crash_reason=crash_reason[k], gates_passed=int(gates_passed[k]), lap_times_s=lap_times_s[k],
                max_speed_mps=float(max_speed_mps[k]))
            self._episode_index += 1
            self._pending.append((summary.SerializeToString(), t_ns))
        self._maybe_flush()

    def _maybe_flush(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_flush < self.policy.flush_every_s:
            return
        self.writer.flush()  # close the chunk of blocks
        if self._pending:
            for data, t_ns in self._pending:
                self.episodes.log(data, log_time=t_ns)
            self._pending.clear()
            self.writer.flush()  # the summaries in a chunk of their own
        self._last_flush = now

    def close(self) -> None:
        self._maybe_flush(force=True)
        self.writer.close()

    def __enter__(self) -> TrainingLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
