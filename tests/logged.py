"""Build a small logged experiment (real MCAP files) for the datasets tests."""

from __future__ import annotations

from pathlib import Path

import torch

from controllers.baseline import BaselineConfig, BaselinePilot
from datasets.sim_source import RolloutLogger
from datasets.writer import RolloutInfo, rollout_path
from sim.config import RacingConfig
from sim.env import RacingEnv
from sim.track import load_track
from workers.race import RaceSummary, fly_races

TINY_TRACK = Path(__file__).parent / "data" / "tiny_loop.yaml"


class DropPilot:
    """Cuts the throttle: crashes into the ground."""

    name = "drop"

    def reset(self, mask=None) -> None:
        return None

    def act(self, inputs) -> torch.Tensor:
        action = torch.zeros(inputs.observation.shape[0], 4)
        action[:, 0] = -1.0
        return action


def fly_logged(root: Path, experiment_id: str, run_id: str, *, n: int = 3, laps: int = 3, pilot: str = "baseline",
               max_time_s: float = 40.0, seed: int = 0, kind: str = "evaluate", name: str | None = None,
               lookahead_m: float = 2.5) -> list[RaceSummary]:
    """``n`` rollouts of ``pilot`` (baseline or drop) on the tiny track, logged as controller ``name``
    (default: the pilot's name)."""
    name = name or pilot
    config = RacingConfig(track=str(TINY_TRACK), laps=laps, max_time_s=max_time_s, initial_state={"race_start_noise_m": 0.2})
    env = RacingEnv(config, num_envs=n, seed=seed)
    controller = BaselinePilot(env.track, env.drone, BaselineConfig(lookahead_m=lookahead_m)) if pilot == "baseline" else DropPilot()
    infos = [RolloutInfo(experiment_id, run_id, f"r{i:03d}", kind=kind, controller=name, pilot=name, pilot_kind="scripted",
                         track="tiny", drone="race_4s", seed=seed + i, extra={"thrust_scale": "1.0"}) for i in range(n)]
    paths = [rollout_path(root, experiment_id, run_id, info.rollout_id) for info in infos]
    logger = RolloutLogger(paths, infos, load_track(str(TINY_TRACK)), control_dt_s=env.control_dt_s,
                           attachments={"track.yaml": ("text/yaml", TINY_TRACK.read_bytes()),
                                        "spec.json": ("application/json", config.model_dump_json().encode())})
    return fly_races(env, controller, seed=seed, logger=logger)
