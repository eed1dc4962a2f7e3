"""The batched simulator as a signal source: its states and race steps -> named signals and events.

    logger = RolloutLogger(paths, infos, track, control_dt_s=env.control_dt_s, model=env.config.model)
    logger.log_reset(env.state, env.params)
    logger.log_step(env.state, env.params, result.command, result.reward, result.info)

The dynamics model names the signals of its state (``sim.models.DynamicsModel.telemetry``); the
race adds the commanded thrust and body rates, the reward and the target gate, and turns each
step's :class:`~sim.race.StepInfo` into race events. Everything then goes through the one
:class:`~datasets.writer.RolloutWriter` that the flight stack and importers use too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from datasets.writer import RolloutInfo, RolloutWriter
from sim.models import MODELS
from sim.race import StepInfo
from sim.task import CrashReason
from sim.track import TrackSpec

RACE_SIGNALS = ("collective_thrust_cmd_mps2", "body_rates_cmd_radps", "reward", "target_gate")
"""What the race adds to the model's signals: the command it flew, its reward, the gate ahead."""


class RolloutLogger:
    """Streams N rollouts of a batched env (one per env) into N MCAP files.

    Call :meth:`log_reset` once with the initial state, :meth:`log_step` after every env step, and
    :meth:`end` for each rollout that has finished (or :meth:`close` for all). Per step it makes
    one tensor of every signal and copies it out of torch once; the writer encodes whole seconds.
    """

    def __init__(self, paths: list[Path], infos: list[RolloutInfo], track: TrackSpec, *, control_dt_s: float,
                 model: str = "nominal", diagnostics: tuple[str, ...] = (), attachments: dict[str, tuple[str, bytes]] | None = None,
                 flush_every_s: float = 1.0, compression: str = "lz4",
                 state_signals: tuple[str, ...] | None = None, telemetry: Callable[[object, object], dict] | None = None) -> None:
        self.model = MODELS.get(model)
        self.diagnostics = tuple(diagnostics)
        """The controller's per-step diagnostics (signal names: solve time, iterations, errors) to log."""
        self.state_signals = tuple(self.model.signals if state_signals is None else state_signals)
        self.telemetry = self.model.telemetry if telemetry is None else telemetry
        """``(params, state) -> {signal: [N] or [N, k] tensor}``: the model's, or a flight's measured state."""
        self.writer = RolloutWriter(paths, infos, track, produces=(*self.state_signals, *RACE_SIGNALS, *self.diagnostics),
                                    period_s=control_dt_s, attachments=attachments, flush_every_s=flush_every_s,
                                    compression=compression)
        self.n = self.writer.n
        self.dt_ns = int(round(control_dt_s * 1e9))
        self.step = 0

    @property
    def active(self) -> np.ndarray:
        return self.writer.active

    def log_reset(self, state: object, params: object) -> None:
        command = state.command_history[:, 0]
        zero = torch.zeros(self.n, dtype=command.dtype)
        self._log(state, params, command, zero, None)

    def log_step(self, state: object, params: object, command: torch.Tensor, reward: torch.Tensor, info: StepInfo,
                 diagnostics: dict[str, np.ndarray] | None = None, *, t_ns: int | None = None) -> None:
        """Log the state after a step for every active rollout, and its race events; ``diagnostics``:
        the controller's values of the step ([N] arrays by signal name; NaN where it has none).
        ``t_ns``: the measured time of the row (flights); default the simulated time, steps x dt."""
        self.step += 1
        self._log(state, params, command, reward, info, diagnostics, t_ns)

    def _log(self, state: object, params: object, command: torch.Tensor, reward: torch.Tensor, info: StepInfo | None,
             diagnostics: dict[str, np.ndarray] | None = None, t_ns: int | None = None) -> None:
        if info is None:
            flags = torch.full((self.n, 4), -1.0, dtype=command.dtype)  # target gate -1, no events
        else:
            flags = torch.stack([t.to(command.dtype) for t in (info.next_gate, info.gate_passed, info.success,
                                                               info.crash_reason)], -1)
        parts = {**self.telemetry(params, state), "_command": command, "reward": reward, "_flags": flags}
        # one tensor, one copy out of torch per step: the simulator's loop pays for little else
        xn = torch.cat([p if p.dim() == 2 else p[:, None] for p in parts.values()], -1).detach().cpu().numpy()
        out, at = {}, 0
        for name, part in parts.items():
            width = part.shape[1] if part.dim() == 2 else 1
            out[name] = xn[:, at : at + width] if width > 1 else xn[:, at]
            at += width
        command_np, flags_np = out.pop("_command"), out.pop("_flags")
        out["collective_thrust_cmd_mps2"] = command_np[:, 0]
        out["body_rates_cmd_radps"] = command_np[:, 1:4]
        out["target_gate"] = flags_np[:, 0]
        for name in self.diagnostics:  # NaN (NULL) where the controller reported nothing
            value = None if diagnostics is None else diagnostics.get(name)
            out[name] = np.full(self.n, np.nan) if value is None else np.asarray(value, dtype=np.float64).reshape(self.n)
        t_ns = self.step * self.dt_ns if t_ns is None else int(t_ns)
        if info is not None and flags_np[:, 1:].any():  # gate passed, finished, crash reason
            self._events(info, t_ns)
        self.writer.log(t_ns, out)

    def event(self, i: int, kind: str, t_ns: int, **fields: object) -> None:
        """A race event of the next row that no StepInfo carries (a flight's failsafe)."""
        self.writer.event(i, kind, t_ns, **fields)

    def _events(self, info: StepInfo, t_ns: int) -> None:
        """The race events of a step in which something happened (the caller checked)."""
        active = self.writer.active
        passed = info.gate_passed.cpu().numpy() & active
        crash = info.crash_reason.cpu().numpy()
        lap = info.lap_completed.cpu().numpy() & active
        success = info.success.cpu().numpy() & active
        pass_t = info.pass_time_s.cpu().double().numpy()
        write = self.writer.event
        for i in np.flatnonzero(passed):
            # the race's interpolated time; a flight's rows carry measured time, so its events do too
            event_t = int(round(pass_t[i] * 1e9)) if t_ns == self.step * self.dt_ns else t_ns
            write(i, "gate_passed", event_t, gate_index=int(info.passed_gate[i]), speed_mps=float(info.pass_speed_mps[i]),
                  margin_m=float(info.pass_margin_m[i]))
            if lap[i]:
                write(i, "lap_completed", event_t, lap_time_s=float(info.lap_time_s[i]), lap_timed=bool(info.lap_timed[i]))
        for i in np.flatnonzero((crash != 0) & active):
            write(i, "crash", t_ns, crash_reason=CrashReason(int(crash[i])).label)
        for i in np.flatnonzero(success):
            write(i, "finished", t_ns)

    def end(self, indices: list[int] | np.ndarray, *, outcome: list[str] | None = None) -> None:
        """Finish the rollouts in ``indices``: their last block and a timeout event if asked, close."""
        self.writer.end(indices, outcome=outcome)

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> RolloutLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
